"""The scripts of benchmarks/ as modules, for tests of their logic."""
import importlib.util
import os


def load(name):
    """benchmarks/<name>.py as a module named <name>_benchmark."""
    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"{name}_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
