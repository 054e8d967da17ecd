"""Check the installed wheel as a user meets it, from a folder outside the checkout.

``python check_wheel.py EXAMPLE`` with the wheel's virtual environment: ``anysafe_trl`` must
come from that environment's site-packages, none of the repository's other top-level folders
may be importable, and the own-task example, copied next to nothing else, must run its smoke
preset through every stage.
"""

import importlib.util
import json
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from importlib.metadata import distribution
from pathlib import Path


def main(example: Path) -> None:
    """Check the wheel's import path and what it ships, then run ``example``'s smoke preset."""
    import anysafe_trl
    import anysafe_trl.pipeline  # noqa: F401  (the pipeline ships in the wheel)

    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    where = Path(anysafe_trl.__file__).resolve()
    if site not in where.parents:
        sys.exit(f"anysafe_trl was imported from {where}, not from the wheel in {site}")
    shipped = {file.parts[0] for file in distribution("anysafe-trl").files}
    extra = {name for name in shipped if name != "anysafe_trl" and not name.endswith(".dist-info")}
    if extra:
        sys.exit(f"the wheel ships {sorted(extra)} beside anysafe_trl")
    for name in ("recipes", "tests", "benchmarks", "examples"):
        spec = importlib.util.find_spec(name)
        places = [] if spec is None else [spec.origin, *(spec.submodule_search_locations or [])]
        if any(place and site in Path(place).resolve().parents for place in places):
            sys.exit(f"{name!r} is importable from the wheel's site-packages")
    with tempfile.TemporaryDirectory() as folder:
        script = Path(shutil.copy(example, folder))
        run_dir = Path(folder) / "runs" / "smoke"
        command = [sys.executable, str(script), "smoke", "--run-dir", str(run_dir), "--no-progress"]
        subprocess.run(command, cwd=folder, check=True)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        if set(metrics) < {"filter", "failure_set", "always_safe"}:
            sys.exit(f"the example's metrics lack its predictors: {sorted(metrics)}")
    print(f"wheel check passed: anysafe_trl {anysafe_trl.__version__} from {where.parent}")


if __name__ == "__main__":
    main(Path(sys.argv[1]).resolve())
