"""Torch's CPU threads, alone and beside other work: wall time of one `koi-sb3 train` command per setting.

Each setting runs the same BC command (`--method bc --steps 0`: demo, BC pretraining, one
evaluation episode) in a fresh run directory, on idle cores and beside a one-thread busy
process (the stand-in for a second training run on the other core), the settings
interleaved so that drift in the machine's speed falls on all of them alike.

    python benchmarks/torch_threads.py --bc-steps 3000 --repeats 2

Settings: two threads (a thread per core) with OpenMP's default wait policy
(`OMP_WAIT_POLICY` empty, which the CLI reads as unset: threads spin a while between parallel
regions), the same with OMP_WAIT_POLICY=PASSIVE (threads sleep; what the CLI sets when the
variable is unset) and `torch_threads=1`. With ``torch_threads=0`` the CLI gives state runs
one thread and pixel runs torch's default, so the first two settings pass their thread count
explicitly. Results:
docs/results/NAME.json; a table printed last (median seconds, and each one's ratio to the
one-thread setting in the same condition).

    python benchmarks/torch_threads.py --parts --repeats 2

times the parts instead, in one fresh process per setting and condition: a BC step, a fine-tuning
update and one action (``predict``) of the learner `koi-sb3 train` builds on drawer-open
(benchmarks/profile_update.py's), the fastest of ``--repeats`` rounds (300 BC steps, 80 updates,
300 actions each). Results: docs/results/torch_threads_parts.json (or NAME.json).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from cost import machine  # benchmarks/ is the script's folder

from koi_sb3.learner.precision import read_cpu_flags

REPO = Path(__file__).resolve().parents[1]
SETTINGS = {  # label: (torch threads, 0 for one per core; OMP_WAIT_POLICY, or None to leave it to the CLI)
    "OpenMP's wait policy": (0, ""),
    "OMP_WAIT_POLICY=PASSIVE": (0, "PASSIVE"),
    "torch_threads=1": (1, None),
}
NEIGHBOUR = "import torch\ntorch.set_num_threads(1)\nx = torch.randn(256, 256)\nwhile True:\n    x @ x\n"


def cpu_flags() -> str:
    """The CPU flags that decide torch's CPU kernels (AVX-512 and its bf16/VNNI parts, AMX)."""
    chosen = sorted(f for f in read_cpu_flags() if f.startswith(("avx512", "amx", "avx_vnni")))
    return " ".join(chosen) or "none of avx512, amx, avx_vnni"


def thread_count(torch_threads: int) -> int:
    """A setting's torch threads: 0 is a thread per core (passed explicitly: the CLI's auto gives state runs one)."""
    return torch_threads or (os.cpu_count() or 1)


def child_environment(wait_policy: str | None) -> dict[str, str]:
    """This process's environment without the thread settings, with ``wait_policy`` as OMP_WAIT_POLICY if given."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env.setdefault("MUJOCO_GL", "egl")
    if wait_policy is not None:
        env["OMP_WAIT_POLICY"] = wait_policy
    return env


PARTS_CHILD = """
import sys, time
import torch as th
th.set_num_threads(int(sys.argv[1]))
from profile_update import build_train_learner
model, env, _ = build_train_learner(256, "fp32")
observation = env.reset()[0]
best = {}
for _ in range(int(sys.argv[2])):
    start = time.perf_counter(); model.pretrain_bc(steps=300); bc = (time.perf_counter() - start) / 300
    for _ in range(5):
        model.train(gradient_steps=1, batch_size=256)
    start = time.perf_counter()
    for _ in range(80):
        model.train(gradient_steps=1, batch_size=256)
    update = (time.perf_counter() - start) / 80
    start = time.perf_counter()
    for _ in range(300):
        model.predict(observation, deterministic=False)
    act = (time.perf_counter() - start) / 300
    for key, value in (("bc_step_ms", bc), ("update_ms", update), ("predict_ms", act)):
        best[key] = round(min(best.get(key, 1e9), value * 1e3), 2)
print(repr(best))
"""


def timed_parts(torch_threads: int, wait_policy: str | None, repeats: int) -> dict[str, float]:
    """One fresh process's fastest BC step, update and action (ms) with these threads and wait policy."""
    env = child_environment(wait_policy or None)  # no CLI here to read an empty value as unset
    command = [sys.executable, "-c", PARTS_CHILD, str(thread_count(torch_threads)), str(repeats)]
    done = subprocess.run(command, env=env, check=True, cwd=Path(__file__).parent, capture_output=True, text=True)
    return ast.literal_eval(done.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def busy_neighbour(busy: bool) -> Iterator[None]:
    """With ``busy``, a one-thread matrix-product loop runs beside the block (killed after it)."""
    if not busy:
        yield
        return
    neighbour = subprocess.Popen([sys.executable, "-c", NEIGHBOUR], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        yield
    finally:
        neighbour.kill()
        neighbour.wait()


def timed_run(command: list[str], torch_threads: int, wait_policy: str | None) -> float:
    env = child_environment(wait_policy)
    run_dir = Path(tempfile.mkdtemp(prefix="koi_threads_"))
    shutil.rmtree(run_dir)  # train wants a directory it creates itself
    try:
        start = time.perf_counter()
        threads = ["--set", f"torch_threads={thread_count(torch_threads)}"]
        subprocess.run([*command, *threads, "--out", str(run_dir)], env=env, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE)
        return time.perf_counter() - start
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="door-unlock-v3")
    parser.add_argument("--bc-steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--name", default="", help="results file name (default: torch_threads, with --parts "
                        "torch_threads_parts)")
    parser.add_argument("--parts", action="store_true", help="time a BC step, an update and an action in-process")
    args = parser.parse_args()
    if args.repeats < 1 or args.bc_steps < 1:
        parser.error(f"--repeats and --bc-steps must be at least 1, got {args.repeats} and {args.bc_steps}")
    if args.parts:
        return run_parts(args)
    koi = shutil.which("koi-sb3") or parser.error("koi-sb3 is not on PATH: install the package (pip install -e .)")
    command = [koi, "train", "--task", args.task, "--method", "bc", "--bc-steps", str(args.bc_steps),
               "--steps", "0", "--eval-episodes", "1"]
    seconds: dict[str, dict[str, list[float]]] = {c: {s: [] for s in SETTINGS} for c in ("idle", "beside a busy core")}
    start = time.perf_counter()
    for condition, times in seconds.items():
        with busy_neighbour(condition != "idle"):
            for _ in range(args.repeats):
                for label, (threads, policy) in SETTINGS.items():
                    times[label].append(round(timed_run(command, threads, policy), 1))
                    print(f"{condition:20s} {label:38s} {times[label][-1]:7.1f} s", flush=True)
    medians = {c: {s: statistics.median(v) for s, v in times.items()} for c, times in seconds.items()}
    out = REPO / "docs" / "results" / f"{args.name or 'torch_threads'}.json"
    record = {"command": "python benchmarks/torch_threads.py " + shlex.join(sys.argv[1:]), "machine": machine(),
              "cpu_flags": cpu_flags(), "date": time.strftime("%Y-%m-%d"),
              "wall_seconds": round(time.perf_counter() - start), "train_command": " ".join(command[1:]),
              "seconds": seconds, "median_seconds": medians}
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"\n{'condition':20s} {'setting':38s} {'median s':>9s} {'/ one thread':>13s}")
    for condition, row in medians.items():
        for label, value in row.items():
            print(f"{condition:20s} {label:38s} {value:9.1f} {value / row['torch_threads=1']:13.2f}")
    print(f"wrote {out}")


def run_parts(args: argparse.Namespace) -> None:
    """``--parts``: per-part times for each setting, on idle cores and beside a busy core."""
    parts: dict[str, dict[str, dict[str, float]]] = {c: {} for c in ("idle", "beside a busy core")}
    start = time.perf_counter()
    for condition, rows in parts.items():
        with busy_neighbour(condition != "idle"):
            for label, (threads, policy) in SETTINGS.items():
                rows[label] = timed_parts(threads, policy, args.repeats)
                print(f"{condition:20s} {label:38s} {rows[label]}", flush=True)
    out = REPO / "docs" / "results" / f"{args.name or 'torch_threads_parts'}.json"
    record = {"command": "python benchmarks/torch_threads.py " + shlex.join(sys.argv[1:]), "machine": machine(),
              "cpu_flags": cpu_flags(), "date": time.strftime("%Y-%m-%d"),
              "wall_seconds": round(time.perf_counter() - start), "ms": parts}
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
