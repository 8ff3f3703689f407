"""The README's API example runs (with smaller budgets)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_api_example_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) == 1
    code = blocks[0]
    assert "model.learn(10_000, progress_bar=True)" in code and "pretrain_bc(steps=20_000, progress_bar=True)" in code
    code = code.replace("model.learn(10_000", "model.learn(400").replace("pretrain_bc(steps=20_000",
                                                                         "pretrain_bc(steps=50")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(README), "exec"), {})
    assert (tmp_path / "koi_door_unlock.zip").exists() and (tmp_path / "demos" / "door-unlock.npz").exists()


def test_the_docs_home_page_shows_the_readmes_tested_example():
    """docs/index.md repeats the README's Python example; the one the test above runs must be the one it shows."""
    index = README.parent / "docs" / "index.md"
    pattern = r"```python\n(.*?)```"
    assert re.findall(pattern, index.read_text(), flags=re.S) == re.findall(pattern, README.read_text(), flags=re.S)
