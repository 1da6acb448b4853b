import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_example(name: str):
    """The module of ``examples/<name>.py`` (the examples are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
