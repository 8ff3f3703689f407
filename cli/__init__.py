"""The `koi-sb3` command line (installed as the package ``koi_sb3_cli``).

Importing it sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment already names a policy (an
empty value keeps OpenMP's own default): torch's OpenMP threads then sleep between parallel regions
instead of spinning. Beside one busy core a BC run took 4.6x as long with OpenMP's default and
1.05x with PASSIVE, measured against one thread; on idle cores the two were level
(docs/benchmarks.md, "What the code costs"). It is set here because OpenMP reads it once, when torch
is first imported.
"""

import os

if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
elif not os.environ["OMP_WAIT_POLICY"]:
    del os.environ["OMP_WAIT_POLICY"]  # libgomp would warn about an empty value
