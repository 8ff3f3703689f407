"""The `koi-sb3` command line (installed as the package ``koi_sb3_cli``).

Importing it keeps POT from loading its JAX, TensorFlow and CuPy backends (``POT_BACKEND_DISABLE_*``,
unless set): the CLI hands POT numpy arrays only, and importing JAX (which the test extra installs)
took about 1.5 s of every command's start. Library users keep POT's own behaviour. OpenMP's
passive wait policy is set by :mod:`koi_sb3` itself, which every command imports before torch.
"""

import os

import koi_sb3  # noqa: F401  (sets OMP_WAIT_POLICY before anything imports torch)

for _backend in ("JAX", "TENSORFLOW", "CUPY"):
    os.environ.setdefault(f"POT_BACKEND_DISABLE_{_backend}", "1")
