"""The import rule between the project's packages (SYSTEM.md "Folders"), read from the code with ``ast``.

- protocols/ (the wire contract) imports nothing of the project;
- runtime/ imports protocols at most;
- firmware_sim/ and controller/ import protocols and runtime; the controller never imports
  firmware_sim or bench: it knows only what a vehicle ECU would know;
- bench/ imports protocols, runtime and the controller (its daemon only in the one-process
  reference), and firmware_sim only in the modules of :data:`BENCH_FIRMWARE_SIM`: the
  one-process reference and what compares with theory. Elsewhere the bench reads of
  firmware_sim only the suspension's parameter file (:data:`BENCH_ANYWHERE`): the
  description of the specimen every campaign runs against, as a real rig's would be;
- scripts/ and tests/ import anything.

Every import counts, also one inside a function or under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Package -> the project packages it may import (besides itself).
ALLOWED: dict[str, frozenset[str]] = {
    "protocols": frozenset(),
    "runtime": frozenset({"protocols"}),
    "firmware_sim": frozenset({"protocols", "runtime"}),
    "controller": frozenset({"protocols", "runtime"}),
    "bench": frozenset({"protocols", "runtime", "controller", "firmware_sim"}),
}

#: The bench modules that may import firmware_sim, and why (a folder: every module in it).
BENCH_FIRMWARE_SIM: dict[str, str] = {
    "bench/reference_loop.py": "the one-process reference the lockstep HIL over CAN must equal",
    "bench/theory.py": "sbds-theory: frequency response, sweeps, simulation, calibration",
    "bench/theory_report.py": "sbds-theory report",
    "bench/theory_results.py": "what sbds-theory computes, shared by its subcommands and its report",
    "bench/duty.py": "sbds-theory duty-sweep: the controller's duty model against the circuit's truth",
    "bench/tuning.py": "sbds-theory tune: the bench roads for the one-process loop, and the active upper bound "
                       "on the firmware's plant",
    "bench/clairvoyant.py": "sbds-theory tune --check --clairvoyant: a damping schedule optimised with the road "
                            "known, replayed on the firmware's plant at its step",
    "bench/procedures/": "drives from the road and network models, analyses against theory",
}

#: What any bench module may import of firmware_sim: the suspension's parameter file.
BENCH_ANYWHERE: tuple[str, ...] = ("firmware_sim.physics.parameters",)

#: The controller's process; the bench drives it over the bus, except in the one-process reference.
CONTROLLER_PROCESS = "controller.daemon"
REFERENCE = "bench/reference_loop.py"


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in one file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # ``from bench import plots`` imports the module bench.plots, ``from bench.plots import xy`` bench.plots.
            out += [(node.lineno, _submodule(module, alias.name)) for alias in node.names]
    return out


def _submodule(module: str, name: str) -> str:
    """``module.name`` where that is a module or package of this tree, else ``module``."""
    where = ROOT.joinpath(*module.split("."), name)
    return f"{module}.{name}" if where.with_suffix(".py").is_file() or where.is_dir() else module


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _in(rel: str, places: dict[str, str] | tuple[str, ...]) -> bool:
    return any(rel == p or (p.endswith("/") and rel.startswith(p)) for p in places)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_what_it_may(package: str) -> None:
    wrong = [f"{_rel(path)}:{line}: {name}" for path in _modules(package) for line, name in _imports(path)
             if name.split(".")[0] in ALLOWED and name.split(".")[0] not in ALLOWED[package] | {package}]
    assert not wrong, f"{package}/ may import {sorted(ALLOWED[package]) or 'nothing'} of the project:\n" + \
        "\n".join(wrong)


def test_the_bench_imports_firmware_sim_only_where_it_compares_with_theory() -> None:
    wrong = [f"{_rel(path)}:{line}: {name}" for path in _modules("bench") for line, name in _imports(path)
             if name.split(".")[0] == "firmware_sim" and not _in(_rel(path), BENCH_FIRMWARE_SIM)
             and not any(name == m or name.startswith(m + ".") for m in BENCH_ANYWHERE)]
    assert not wrong, ("only " + ", ".join(BENCH_FIRMWARE_SIM) + " may import firmware_sim (the others its "
                       "parameter file at most):\n" + "\n".join(wrong))


def test_the_bench_runs_the_controller_process_only_in_the_reference() -> None:
    wrong = [f"{_rel(path)}:{line}: {name}" for path in _modules("bench") for line, name in _imports(path)
             if (name == CONTROLLER_PROCESS or name.startswith(CONTROLLER_PROCESS + ".")) and _rel(path) != REFERENCE]
    assert not wrong, f"only {REFERENCE} may import {CONTROLLER_PROCESS}:\n" + "\n".join(wrong)


def test_the_named_exceptions_exist_and_are_used() -> None:
    # A stale entry would allow a future import nobody meant to allow.
    for place in BENCH_FIRMWARE_SIM:
        files = _modules(place) if place.endswith("/") else [ROOT / place]
        assert all(f.is_file() for f in files) and files, place
        assert any(n.split(".")[0] == "firmware_sim" for f in files for _, n in _imports(f)), place
    assert any(n == CONTROLLER_PROCESS for _, n in _imports(ROOT / REFERENCE))
