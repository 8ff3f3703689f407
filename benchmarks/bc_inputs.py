"""What BC from one demo needs to see to work on other task variations: policy inputs compared.

For each task, seed and input map, BC-pretrains `KOIDDPG`'s actor on one scripted-expert demo
(recorded on variation 0, the paper protocol; cut at success + 10 unless --demo-length full) with
the library's own `pretrain_bc`, then
evaluates it on all 50 variations (the paper protocol's evaluation env). The input maps:

- ``observation``: the 39 Meta-World values (``policy_inputs=observation``);
- ``relative``: hand minus object, object minus goal, gripper, orientation, 11 values
  (``policy_inputs=relative``, ``koi_sb3.features.relative_state``);
- ``relative+displacements``: the same plus the hand's and object's displacement since the
  previous frame, 17 values (what ``features=relative`` compares in the OT cost).

    python benchmarks/bc_inputs.py --tasks drawer-open-v3 button-press-topdown-v3 --seeds 0 --bc-steps 20000

Results: docs/results/NAME.json; a table printed last.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from cost import machine  # noqa: E402 (benchmarks/ is the script's folder)

from koi_sb3.config import config_for_protocol  # noqa: E402
from koi_sb3.demos import load_demos  # noqa: E402
from koi_sb3.evaluation import evaluate_success  # noqa: E402
from koi_sb3.features import RelativeMetaWorldFeatures, relative_state  # noqa: E402
from koi_sb3.metaworld_env import PAPER_TASKS  # noqa: E402
from koi_sb3.pipeline import build_model, collect_demos, make_task_env  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
INPUTS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "observation": lambda observations: np.asarray(observations, dtype=np.float64),
    "relative": relative_state,
    "relative+displacements": lambda observations: RelativeMetaWorldFeatures.relative(
        np.atleast_2d(observations)).reshape(*np.shape(observations)[:-1], 17),
}


def mapped(env: gym.Env[Any, Any], transform: Callable[[np.ndarray], np.ndarray]) -> gym.Env[Any, Any]:
    shape = transform(np.zeros(39)).shape
    return gym.wrappers.TransformObservation(env, transform, gym.spaces.Box(-np.inf, np.inf, shape, np.float64))


def bc_success(task: str, seed: int, inputs: str, bc_steps: int, episodes: int, demo_file: Path) -> float:
    """Success of the BC policy on ``episodes`` evaluation variations, trained on the demo in ``demo_file``."""
    # policy_inputs=observation: the maps above are applied here, not by the pipeline.
    config = config_for_protocol("paper", task=task, seed=seed, method="bc", bc_steps=bc_steps, torch_threads=1,
                                 policy_inputs="observation")
    transform = INPUTS[inputs]
    demos = [replace(d, observations=transform(d.observations)) for d in load_demos(demo_file)]
    model = build_model(config, mapped(make_task_env(config), transform), demos)
    model.pretrain_bc(bc_steps, config.bc_batch_size, config.bc_learning_rate)
    rate = evaluate_success(model, mapped(make_task_env(config, evaluation=True), transform), episodes).success_rate
    assert rate is not None  # Meta-World reports success
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    parser.add_argument("--inputs", nargs="+", default=list(INPUTS), choices=list(INPUTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--bc-steps", type=int, default=20_000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--demo-length", default="cut", choices=["cut", "full"],
                        help="the recorded demo (cut: what docs/results/s11_bc_inputs*.json used)")
    parser.add_argument("--name", default="bc_inputs")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for task in args.tasks:
            demo_file = Path(folder) / f"{task}.npz"
            collect_demos(config_for_protocol("paper", task=task, demo_length=args.demo_length), demo_file)
            for inputs in args.inputs:
                for seed in args.seeds:
                    success = bc_success(task, seed, inputs, args.bc_steps, args.episodes, demo_file)
                    rows.append({"task": task, "inputs": inputs, "seed": seed, "success": success})
                    print(f"{task} {inputs} seed {seed}: {success:.2f}", flush=True)
    elapsed = time.perf_counter() - start
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps({"command": "python benchmarks/bc_inputs.py " + shlex.join(sys.argv[1:]),
                               "machine": machine(), "date": time.strftime("%Y-%m-%d"), "seconds": round(elapsed),
                               "bc_steps": args.bc_steps, "episodes": args.episodes, "rows": rows}, indent=1) + "\n")
    print("| task | " + " | ".join(args.inputs) + " |")
    print("|---|" + "---|" * len(args.inputs))
    for task in args.tasks:
        cells = [", ".join(f"{r['success']:.2f}" for r in rows if r["task"] == task and r["inputs"] == inputs)
                 for inputs in args.inputs]
        print(f"| {task} | " + " | ".join(cells) + " |")
    print(f"wrote {out} ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()
