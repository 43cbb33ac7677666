"""The shape of the code: layers that import downwards only, no import cycles, no private names used
across modules, a complexity bound, JSON written only through the strict writer, no torch where no
network runs."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("geoservice", "learn", "api")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _sources(*folders: str) -> dict[str, tuple[Path, ast.Module]]:
    out = {}
    for folder in folders:
        for path in sorted((REPO / folder).rglob("*.py")):
            out[_module_name(path)] = (path, ast.parse(path.read_text(), str(path)))
    return out


def _imports(name: str, tree: ast.Module) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) of every import statement, at any depth (the project
    imports absolutely; a relative import is reported with a leading dot)."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append(("." * node.level + (node.module or ""), [a.name for a in node.names], node.lineno))
    return found


SOURCES = _sources(*PACKAGES)


def _project_target(module: str, names: list[str]) -> list[str]:
    """The project modules an import statement loads: ``from a.b import c`` loads a.b.c when it is a module."""
    targets = [module] if module in SOURCES else []
    targets += [f"{module}.{n}" for n in names if f"{module}.{n}" in SOURCES]
    return targets


def test_imports_are_absolute() -> None:
    relative = [f"{SOURCES[n][0].relative_to(REPO)}:{line}" for n, (_, tree) in SOURCES.items()
                for module, _, line in _imports(n, tree) if module.startswith(".")]
    assert not relative, relative


def test_no_import_cycles() -> None:
    graph = {name: set() for name in SOURCES}
    for name, (_, tree) in SOURCES.items():
        for module, names, _ in _imports(name, tree):
            graph[name] |= {t for t in _project_target(module, names) if t != name}
    # a package's __init__ that re-exports its modules is not a cycle with them
    for name in graph:
        graph[name] = {t for t in graph[name] if not name.startswith(t + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycle = [*stack[stack.index(m):], m]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


@pytest.mark.parametrize(("package", "forbidden"), [
    ("geoservice", ("torch", "learn", "api", "fastapi", "starlette", "uvicorn")),
    ("learn", ("api", "fastapi", "starlette", "uvicorn")),
])
def test_layers_import_downwards_only(package: str, forbidden: tuple[str, ...]) -> None:
    bad = [f"{SOURCES[name][0].relative_to(REPO)}:{line} imports {module}"
           for name, (_, tree) in SOURCES.items() if name.split(".")[0] == package
           for module, _, line in _imports(name, tree) if module.split(".")[0] in forbidden]
    assert not bad, "\n".join(bad)


# The rooms of geoservice, each importing only from those before it (and the top modules: types,
# errors and the small helpers), as the package's docstring draws them; synth renders drives with
# the readers and the geometry only.
GEOSERVICE_ROOMS = {
    "geometry": set(),
    "kitti": {"geometry"},
    "depth": {"geometry", "kitti"},
    "poses": {"geometry", "kitti", "depth"},
    "synth": {"geometry", "kitti"},
}


def _room(module: str) -> str | None:
    """The room of a geoservice module ("top" for geoservice.types and its like), None outside."""
    parts = module.split(".")
    if parts[0] != "geoservice":
        return None
    return parts[1] if len(parts) > 2 and parts[1] in GEOSERVICE_ROOMS else "top"


def test_geoservice_rooms_import_downwards_only() -> None:
    assert {n.split(".")[1] for n in SOURCES if n.count(".") >= 2 and n.startswith("geoservice.")} == set(
        GEOSERVICE_ROOMS), "a new room of geoservice: give it its place in GEOSERVICE_ROOMS"
    bad = []
    for name, (path, tree) in SOURCES.items():
        room = _room(name)
        if room is None:
            continue
        allowed = {"top", room} | GEOSERVICE_ROOMS.get(room, set())
        for module, names, line in _imports(name, tree):
            for target in _project_target(module, names) or [module]:
                if _room(target) is not None and _room(target) not in allowed:
                    bad.append(f"{path.relative_to(REPO)}:{line} ({room}) imports {target} ({_room(target)})")
    assert not bad, "\n".join(bad)


# The rooms and top modules of learn, each importing only those before it in this order (the warping
# geometry, the networks and their registry, the configs that name them, the losses' math, the data
# pipeline, deployment, evaluation, and training, which uses them all).
LEARN_ORDER = ("warping", "networks", "config", "precision", "checkpoint", "losses", "data", "deploy", "evaluation",
               "training")


def test_learn_rooms_import_downwards_only() -> None:
    rooms = {n.split(".")[1] for n in SOURCES if n.startswith("learn.")}
    assert rooms == set(LEARN_ORDER), f"a room or top module of learn without its place: {rooms ^ set(LEARN_ORDER)}"
    bad = []
    for name, (path, tree) in SOURCES.items():
        if not name.startswith("learn."):
            continue
        room = LEARN_ORDER.index(name.split(".")[1])
        for module, names, line in _imports(name, tree):
            for target in _project_target(module, names) or [module]:
                parts = target.split(".")
                if parts[0] == "learn" and len(parts) > 1 and parts[1] in LEARN_ORDER \
                        and LEARN_ORDER.index(parts[1]) > room:
                    bad.append(f"{path.relative_to(REPO)}:{line} imports {target}")
    assert not bad, "\n".join(bad)


# The rooms of api in the order they may import one another: the frame sources and runners, the
# service, its clients (which may name the service's headers and run one in a thread), and the command
# line over them all. Inside the service: the traffic rules, the jobs, the request and answer formats,
# then the routers, which only the app mounts; its top modules (settings, model, state, pose lookup)
# are shared by its rooms.
API_ORDER = ("version", "frames", "service", "client", "cli")
SERVICE_ORDER = ("traffic", "jobs", "io", "routers")


def _rank(module: str, prefix: str, order: tuple[str, ...]) -> int | None:
    """The index in ``order`` of the room of ``module`` below ``prefix`` (None outside or at the top)."""
    parts = module.split(".")
    depth = prefix.count(".") + 1
    if module.split(".")[:depth] != prefix.split(".") or len(parts) <= depth or parts[depth] not in order:
        return None
    return order.index(parts[depth])


def test_api_rooms_import_downwards_only() -> None:
    assert {n.split(".")[1] for n in SOURCES if n.startswith("api.")} == set(API_ORDER), \
        "a room of api without its place in API_ORDER"
    assert {n.split(".")[2] for n in SOURCES if n.startswith("api.service.") and n.count(".") >= 3} == set(
        SERVICE_ORDER), "a room of api.service without its place in SERVICE_ORDER"
    bad = []
    for name, (path, tree) in SOURCES.items():
        if not name.startswith("api."):
            continue
        for module, names, line in _imports(name, tree):
            for target in _project_target(module, names) or [module]:
                for prefix, order in (("api", API_ORDER), ("api.service", SERVICE_ORDER)):
                    mine, theirs = _rank(name, prefix, order), _rank(target, prefix, order)
                    # A top module of the service is below its rooms, except that only the app mounts routers.
                    if mine is None and prefix == "api.service" and name.startswith("api.service."):
                        mine = len(order) - 1 if name == "api.service.app" else len(order) - 2
                    if mine is not None and theirs is not None and theirs > mine:
                        bad.append(f"{path.relative_to(REPO)}:{line} imports {target}")
    assert not bad, "\n".join(bad)


# Small modules with one job each, and classes that do one thing (docs/ARCHITECTURE.md).
MAX_MODULE_LINES = 300
MAX_CLASS_LINES = 150


def test_modules_and_classes_are_small() -> None:
    long = []
    for path, tree in SOURCES.values():
        if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES:
            long.append(f"{path.relative_to(REPO)}: {n} lines")
        long += [f"{path.relative_to(REPO)}:{c.lineno} class {c.name}: {c.end_lineno - c.lineno + 1} lines"
                 for c in ast.walk(tree)
                 if isinstance(c, ast.ClassDef) and c.end_lineno - c.lineno + 1 > MAX_CLASS_LINES]
    assert not long, "\n".join(long)


# Names with a leading underscore that are documented public API: os._exit is the standard library's
# exit without interpreter teardown (https://docs.python.org/3/library/os.html#os._exit).
PUBLIC_UNDERSCORED = frozenset({"os._exit"})


def test_no_private_name_is_used_across_modules() -> None:
    everything = {**SOURCES, **_sources("bench", "tests")}
    bad = []
    for name, (path, tree) in everything.items():
        aliases = {}
        for module, names, line in _imports(name, tree):
            project = module.split(".")[0] in PACKAGES
            for n in names:
                if project and n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{path.relative_to(REPO)}:{line} imports {module}.{n}")
                if f"{module}.{n}" in SOURCES:
                    aliases[n] = f"{module}.{n}"
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
                continue
            owner = node.value.id if isinstance(node.value, ast.Name) else None
            if owner in aliases:
                bad.append(f"{path.relative_to(REPO)}:{node.lineno} uses {aliases[owner]}.{node.attr}")
            elif owner not in ("self", "cls") and ast.unparse(node) not in PUBLIC_UNDERSCORED:
                # another object's private state (or a library's)
                bad.append(f"{path.relative_to(REPO)}:{node.lineno} uses {ast.unparse(node)}")
    assert not bad, "\n".join(bad)


def test_json_is_written_only_by_the_strict_writer() -> None:
    """``json.dump(s)`` writes NaN and Infinity, which is not JSON: every writer goes through
    geoservice.jsonio, which writes null instead."""
    bad = []
    for name, (path, tree) in SOURCES.items():
        if name == "geoservice.jsonio":
            continue
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr in ("dump", "dumps") and isinstance(node.value, ast.Name)
                    and node.value.id == "json"):
                bad.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not bad, "json.dump(s) outside geoservice/jsonio.py: " + ", ".join(bad)


def test_ruff_is_clean_with_a_complexity_bound() -> None:
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--select", "C901", "--config",
                        "lint.mccabe.max-complexity = 10", *PACKAGES], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=REPO, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr


_PROBE = """
import sys
from api.cli.main import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
heavy = ("torch", "learn", "fastapi", "uvicorn", "matplotlib")
print("IMPORTED", ",".join(sorted(m for m in heavy if m in sys.modules)))
sys.exit(code)
"""


def _imported(argv: list[str], **kw) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Run ``lidartouch argv`` in a new interpreter: the result and the heavy packages it imported."""
    r = subprocess.run([sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, cwd=REPO, timeout=600,
                       **kw)
    last = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    assert last.startswith("IMPORTED"), r.stdout[-500:] + r.stderr[-2000:]
    return r, set(filter(None, last.removeprefix("IMPORTED").strip().split(",")))


@pytest.mark.parametrize("argv", [["--help"], ["sparsify", "--help"], ["complete", "--help"], ["info", "--help"],
                                  ["poses", "build", "--help"], ["synth", "--help"]], ids=" ".join)
def test_geometry_commands_do_not_import_torch(argv: list[str]) -> None:
    r, imported = _imported(argv)
    assert r.returncode == 0, r.stderr
    assert not imported, imported


def test_a_pose_build_does_not_import_torch(synth_root: Path, tmp_path: Path) -> None:
    r, imported = _imported(["poses", "build", "--drive", str(synth_root), "--cache", str(tmp_path / "c.sqlite"),
                             "--offsets", "-1,1", "--workers", "1", "-q"])
    assert r.returncode == 0, r.stderr
    assert "pairs" in r.stdout and not imported  # the build's table: it ran


def test_a_sparsify_run_does_not_import_torch(synth_root: Path, tmp_path: Path) -> None:
    r, imported = _imported(["sparsify", "--drive", str(synth_root), "--out", str(tmp_path / "s"), "-q"])
    assert r.returncode == 0, r.stderr
    assert not imported and len(list((tmp_path / "s").glob("*.png"))) == 6


def test_a_service_without_a_model_does_not_import_torch(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIDARTOUCH_")}
    r, imported = _imported(["serve", "--check"], env=env)
    assert r.returncode == 0, r.stderr
    assert "torch" not in imported and "learn" not in imported and "fastapi" in imported


def test_inference_does_not_import_the_training_parts() -> None:
    """predict, evaluate and the service load a model without the dataset, the trainer, SciPy's k-d
    tree or GTSAM (a third of a second of start-up, docs/benchmarks.md#predict)."""
    probe = ("import sys, api.cli.predict, learn.deploy.inference; "
             "print(','.join(m for m in ('learn.data.dataset', 'learn.training', 'scipy.spatial', 'gtsam', "
             "'matplotlib', 'tensorboard') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", r.stdout
