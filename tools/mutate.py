"""Mutation testing of the core modules with mutmut: `make mutate`, or

    python tools/mutate.py                      # every module in TARGETS, one after the other
    python tools/mutate.py clvit/metrics.py     # one module

For each module, one at a time (the build machine is shared):

1. copy the package, its pyproject.toml, that module's fast unit tests (TARGETS) and the
   helpers beside them in tests/ to .mutate/<module>/, with a [tool.mutmut] table that mutates that module only;
2. `mutmut run --max-children 1` there: every mutant is run against the tests that reach the
   mutated function (mutmut records which do, from one clean run of the listed tests);
3. print the module's score, killed / (mutants - skipped), and every surviving mutant as a diff.

A survivor named in docs/mutation.md (with the reason it is equivalent: no test can tell it
from the original) is marked there, and a second score counts it as not a defect.

To cover another module, add one line to TARGETS: the module's path and the test files that
exercise it quickly (seconds, not minutes; no training, no model hub). The scratch copies stay in
.mutate/ (ignored by git), so `cd .mutate/<module> && mutmut show NAME` or `mutmut browse`
works afterwards.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# module -> the fast unit tests that exercise it
TARGETS: dict[str, list[str]] = {
    "clvit/metrics.py": ["tests/test_metrics.py", "tests/test_metrics_properties.py"],
    "clvit/lines.py": ["tests/test_lines.py", "tests/test_lines_properties.py"],
    "clvit/navigation.py": [
        "tests/test_navigation.py",
        "tests/test_navigation_properties.py",
        "tests/test_lines.py",
        "tests/test_control.py",
        "tests/test_detect_pipeline.py",  # steer: junctions and flooded masks
    ],
    "clvit/checkpoint.py": ["tests/test_checkpoint.py", "tests/test_checkpoint_meta.py", "tests/test_hardening.py"],
    "clvit/control.py": ["tests/test_control.py"],
    "clvit/camera.py": ["tests/test_camera.py"],
    "clvit/io.py": [
        "tests/test_io.py",
        "tests/test_io_files.py",
        "tests/weak/test_weak_hardening.py",
        "tests/weak/test_formats.py",
    ],
}
# the annotation formats: their own tests and the fuzzing of bad files
for _format in ("cvat", "coco", "labelme", "shapes", "labels", "importer"):
    TARGETS[f"clvit/weak/formats/{_format}.py"] = [
        "tests/weak/test_formats.py",
        "tests/weak/test_formats_readers.py",
        "tests/weak/test_formats_shapes.py",
        "tests/weak/test_formats_importer.py",
        "tests/weak/test_formats_cvat_export.py",
        "tests/weak/test_weak_hardening.py",
    ]


MUTMUT_TABLE = """
[tool.mutmut]
source_paths = ["clvit"]
only_mutate = ["{module}"]
pytest_add_cli_args_test_selection = {tests}
pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x"]
"""


def documented_equivalents() -> set[str]:
    page = ROOT / "docs" / "mutation.md"
    return set(re.findall(r"`(clvit\.[^`]+__mutmut_\d+)`", page.read_text())) if page.exists() else set()


def prepare(module: str, tests: list[str]) -> Path:
    work = ROOT / ".mutate" / Path(module).stem
    shutil.rmtree(work, ignore_errors=True)
    (work / "tests").mkdir(parents=True)
    shutil.copytree(ROOT / "clvit", work / "clvit", ignore=shutil.ignore_patterns("__pycache__"))
    tests = [t for t in tests if (ROOT / t).exists()]
    # the listed tests and everything they may import or read (conftest, helpers, data), not
    # the other test files
    for item in (ROOT / "tests").iterdir():
        if item.name == "__pycache__" or (item.name.startswith("test_") and f"tests/{item.name}" not in tests):
            continue
        if item.is_dir():
            shutil.copytree(item, work / "tests" / item.name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(item, work / "tests" / item.name)
    pyproject = (ROOT / "pyproject.toml").read_text()
    (work / "pyproject.toml").write_text(pyproject + MUTMUT_TABLE.format(module=module, tests=json.dumps(tests)))
    return work


def mutmut(work: Path, *args: str, quiet: bool = False) -> str:
    exe = Path(sys.executable).with_name("mutmut")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH="")
    done = subprocess.run(
        [str(exe), *args], check=False, cwd=work, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    if done.returncode and not quiet:
        sys.exit(f"error: mutmut {' '.join(args)} failed in {work}:\n{done.stdout[-3000:]}")
    return done.stdout


def mutate(module: str, tests: list[str], equivalents: set[str]) -> dict:
    start = time.monotonic()
    work = prepare(module, tests)
    log = mutmut(work, "run", "--max-children", "1", quiet=True)  # its exit code is not the score
    mutmut(work, "export-cicd-stats")
    stats = json.loads((work / "mutants" / "mutmut-cicd-stats.json").read_text())
    if stats["total"] and not any(stats.get(k, 0) for k in ("killed", "survived", "timeout", "suspicious")):
        # the unmutated code failed its own tests (or they could not be collected): nothing was run
        sys.exit(f"error: {module}: the tests fail without any mutant, see {work}:\n{log[-3000:]}")
    tested = stats["total"] - stats.get("skipped", 0)
    killed = stats.get("killed", 0) + stats.get("timeout", 0)
    status = dict(
        line.strip().rsplit(": ", 1)
        for line in mutmut(work, "results", "--all", "true").splitlines()
        if "__mutmut_" in line
    )
    not_killed = sorted(
        (n for n, s in status.items() if s not in ("killed", "timeout", "skipped")),
        key=lambda n: (n.rsplit("__mutmut_", 1)[0], int(n.rsplit("_", 1)[1])),
    )
    equivalent = [n for n in not_killed if n in equivalents]
    print(
        f"\n== {module}: {killed}/{tested} killed = {100 * killed / max(tested, 1):.1f} %  "
        f"({len(equivalent)} more documented equivalent: "
        f"{100 * (killed + len(equivalent)) / max(tested, 1):.1f} %)  "
        f"tests: {' '.join(tests)}  [{time.monotonic() - start:.0f} s]"
    )
    for name in not_killed:
        mark = "  (equivalent, docs/mutation.md)" if name in equivalents else ""
        print(f"-- {name}: {status[name]}{mark}")
        if not mark:
            diff = mutmut(work, "show", name, quiet=True)
            print(
                "\n".join(
                    f"     {line}" for line in diff.splitlines() if line[:1] in "+-" and line[:3] not in ("---", "+++")
                )
            )
    return {
        "module": module,
        "killed": killed,
        "tested": tested,
        "equivalent": len(equivalent),
        "not_killed": not_killed,
    }


def main(argv: list[str]) -> int:
    sys.stdout.reconfigure(line_buffering=True)  # progress shows up in a log file as it comes
    modules = argv or list(TARGETS)
    unknown = [m for m in modules if m not in TARGETS]
    if unknown:
        sys.exit(f"error: {', '.join(unknown)}: not in TARGETS of tools/mutate.py ({', '.join(TARGETS)})")
    equivalents = documented_equivalents()
    results = [mutate(m, TARGETS[m], equivalents) for m in modules]
    print("\nmodule                  killed/tested   score   with documented equivalents")
    for r in results:
        print(
            f"{r['module']:<24}{r['killed']:>6}/{r['tested']:<8}{100 * r['killed'] / max(r['tested'], 1):6.1f} %"
            f"   {100 * (r['killed'] + r['equivalent']) / max(r['tested'], 1):6.1f} %"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
