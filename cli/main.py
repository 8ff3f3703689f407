"""`koi-sb3`: collect demos, compute key states, train, evaluate and plot, on Meta-World or any gymnasium env.

Each command parses options, builds a config and calls the library (koi_sb3.runs.pipeline, koi_sb3.suites,
koi_sb3.envs.demo_sources); the commands are registered on :data:`app` here, in the order `--help` lists them.
"""

from __future__ import annotations

from koi_sb3_cli import data, reports, training
from koi_sb3_cli.app import app

__all__ = ["app"]

for _command in (data.collect, data.keystates, training.train, training.evaluate, reports.plot, reports.diagnose,
                 reports.reward, reports.sweep):
    app.command()(_command)

if __name__ == "__main__":
    app()
