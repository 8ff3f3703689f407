"""The CLI as a test calls it: `invoke("train", "--steps", 100, ...)` with any argument types."""

from koi_sb3_cli.main import app
from typer.testing import CliRunner

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)
