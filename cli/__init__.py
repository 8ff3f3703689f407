"""The `koi-sb3` command line (installed as the package ``koi_sb3_cli``).

Importing it sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment already names a policy (an
empty value keeps OpenMP's own default): torch's OpenMP threads then sleep between parallel regions
instead of spinning. Beside one busy core a BC run took 4.6x as long with OpenMP's default and
1.05x with PASSIVE, measured against one thread; on idle cores the two were level
(docs/benchmarks.md, "What the code costs"). It is set here because OpenMP reads it once, when torch
is first imported.

It also keeps POT from loading its JAX, TensorFlow and CuPy backends (``POT_BACKEND_DISABLE_*``,
unless set): the CLI hands POT numpy arrays only, and importing JAX (which the test extra installs)
took about 1.5 s of every command's start. Library users keep POT's own behaviour.
"""

import os

if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
elif not os.environ["OMP_WAIT_POLICY"]:
    del os.environ["OMP_WAIT_POLICY"]  # libgomp would warn about an empty value

for _backend in ("JAX", "TENSORFLOW", "CUPY"):
    os.environ.setdefault(f"POT_BACKEND_DISABLE_{_backend}", "1")
