"""The package's layering: importing one layer does not pull in the ones above it."""

import subprocess
import sys


def test_importing_the_reward_layer_does_not_import_sb3():
    """`import koi_sb3.ot.rewards` stays on its layer (numpy, POT): the package's names load lazily."""
    code = "import sys, koi_sb3.ot.rewards; print('stable_baselines3' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_known_third_party_warnings_are_filtered_and_every_skip_says_why():
    """The tests that meet gymnasium's checker, Meta-World's experts, Minari's collector, POT's fixed-iteration
    Sinkhorn and SB3's schedules print no warning summary, and each skipped test gives its reason."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parent.parent
    selected = ["tests/test_wrapper.py::test_check_env_passes",
                "tests/test_wrapper.py::test_check_env_passes_on_a_registered_env",
                "tests/test_demo_sources.py::test_a_minari_dataset_becomes_demos",
                "tests/test_demo_sources.py::test_a_model_whose_actions_differ_is_refused",
                "tests/test_rewards.py::test_matches_pot_reference_exactly",
                "tests/test_metaworld_env.py", "tests/test_precision.py",
                "koi_sb3/learner/networks.py", "koi_sb3/learner/algorithm.py", "koi_sb3/runs/sweep.py",
                "koi_sb3/envs/demo_sources.py"]
    result = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:xdist", "-p", "no:cacheprovider", "-q",
                             *selected], cwd=root, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stdout[-3000:]
    assert "warnings summary" not in result.stdout, result.stdout[-3000:]
    skipped = [line for line in result.stdout.splitlines() if line.startswith("SKIPPED")]
    assert all("+SKIP" not in line for line in skipped), skipped  # a doctest skipped whole says nothing
    assert all(line.split(":", 2)[-1].strip() for line in skipped), skipped


# The subpackages in layers: a module imports from its own layer or the ones before it, never after.
LAYERS = {"demos": 0, "choices": 0, "_files": 0, "ot": 1, "keystates": 1, "envs": 2, "learner": 3, "suites": 4,
          "runs": 5}


def test_no_module_imports_from_a_later_layer():
    """Imports outside ``if TYPE_CHECKING:`` blocks, in functions too, go down the layers of koi_sb3."""
    import ast
    from pathlib import Path

    package = Path(__file__).resolve().parents[1] / "koi_sb3"
    upward = []
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).parts
        if parts[0] == "__init__.py":
            continue  # the package's lazy exports name every layer
        layer = LAYERS[parts[0].removesuffix(".py")]
        tree = ast.parse(path.read_text())
        checking = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                    and "TYPE_CHECKING" in ast.unparse(block.test) for node in ast.walk(block)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("koi_sb3.") \
                    and id(node) not in checking:
                target = node.module.split(".")[1]
                if LAYERS[target] > layer:
                    upward.append(f"{path.relative_to(package)} imports {node.module}")
    assert upward == []


def test_the_code_stays_within_its_size_targets():
    """benchmarks/code_counts.py --check: config fields, KOIDDPG's own parameters, class, module and function
    lengths within their limits."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "code_counts.py"
    result = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True, timeout=300,
                            check=False)
    assert result.returncode == 0, result.stdout


def test_the_product_names_no_sitting_that_changed_it():
    """README, docs, code, notebooks, results files and tests say what the code does, not which sitting changed it:
    "session" followed by a number appears only in CHANGELOG.md."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=root,
                            capture_output=True, text=True, check=False)
    paths = [root / p for p in listed.stdout.split()] if listed.returncode == 0 else [
        p for p in root.rglob("*") if p.is_file() and not {".git", ".venv", "runs", "site"} & set(p.parts)]
    pattern = re.compile(r"session[\s_-]*\d", re.IGNORECASE)
    found = []
    for path in paths:
        if path.name == "CHANGELOG.md" or not path.is_file() or path.suffix in {".png", ".zip", ".npz", ".pkl"}:
            continue
        text = path.read_text(errors="ignore")
        found += [f"{path.relative_to(root)}: {match.group(0)!r}" for match in pattern.finditer(text)]
    assert found == []
