"""The architecture, checked on the source: imports go downward and never into another package's privates."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("segment", "sims", "tentacle", "transport")
#: What each package may import from the others (design: tentacle -> sims, transport -> segment).
ALLOWED = {"segment": set(), "sims": {"segment"}, "transport": {"segment"}, "tentacle": {"segment", "sims", "transport"}}
#: The package each test file examines from the inside (it may read that package's private modules).
TESTED = {"test_segment.py": "segment", "test_sysid.py": "segment", "test_trace.py": "segment",
          "test_sims.py": "sims", "test_tentacle.py": "tentacle", "test_cli.py": "tentacle", "test_e2e.py": "tentacle",
          "test_cli_reliability.py": "tentacle",
          "test_transport.py": "transport", "test_kinematics.py": "tentacle",
          "test_dynamics.py": "tentacle", "test_plan.py": "tentacle", "test_serial.py": "segment",
          "test_embedded.py": "segment", "test_node.py": "tentacle", "test_deploy.py": "tentacle",
          "test_protocol.py": "transport", "test_security.py": "transport", "test_firmware_ctrl.py": "segment",
          "test_acl.py": "transport",
          "test_firmware_wire.py": "segment", "test_sil.py": "tentacle", "test_firmware_size.py": "tentacle",
          "test_protocol_doc.py": "transport", "test_protocol_doc_vectors.py": "transport",
          "test_deploy_args.py": "tentacle",
          "test_feedforward.py": "tentacle", "test_adaptive.py": "segment", "test_firmware_laws.py": "segment",
          "test_deploy_feedforward.py": "tentacle", "test_workflow.py": "tentacle",
          "test_firmware_qemu.py": "segment", "test_firmware_arm.py": "segment",
          "test_distributed.py": "tentacle", "test_rollout.py": "sims", "test_firmware_build.py": "segment",
          "test_firmware_cobs.py": "segment", "test_chaos.py": "tentacle", "test_compare.py": "tentacle",
          "test_tune.py": "tentacle", "test_coupled_fit.py": "tentacle",
          "test_payload.py": "tentacle"}
#: The only modules that may import rerun and matplotlib (visualization).
DRAWING_MODULES = {"rerun": {"tentacle/viz/_rerun.py"}, "matplotlib": {"tentacle/viz/_figures.py"}}
#: The public faces: each has ``__all__``, and every name in it has a docstring.
FACES = ("segment", "segment.sysid", "segment.embedded", "segment.firmware", "sims", "transport", "tentacle",
         "tentacle.deploy", "tentacle.bench", "tentacle.viz", "tentacle.cli")
#: The most private imports the tests may keep (each with a one-line reason where it is made).
MAX_PRIVATE_TEST_IMPORTS = 10


def imported_modules(path: Path):
    """Every absolute module an import statement in ``path`` names (``from a import b`` gives ``a`` and ``a.b``)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
            for alias in node.names:
                yield node.lineno, f"{node.module}.{alias.name}"


def private_part(module: str) -> bool:
    """Whether a dotted name reaches below its package's public surface (a ``_name`` component)."""
    return any(part.startswith("_") and not part.startswith("__") for part in module.split(".")[1:])


def sources():
    for package in PACKAGES:
        yield from ((package, p) for p in sorted((ROOT / package).rglob("*.py")))


@pytest.mark.parametrize("package, path", list(sources()), ids=lambda v: str(v).rsplit("/", 2)[-1])
def test_packages_import_downward_and_only_public_names_of_others(package, path):
    for line, module in imported_modules(path):
        root = module.split(".")[0]
        if root not in PACKAGES or root == package:
            continue
        where = f"{path.relative_to(ROOT)}:{line} imports {module}"
        assert root in ALLOWED[package], f"{where}: {package} may import only {sorted(ALLOWED[package])}"
        assert not private_part(module), f"{where}: another package's private module (use its public or internal API)"


def test_tests_read_privates_only_of_the_package_they_test():
    for path in sorted((ROOT / "tests").glob("*.py")):
        own = TESTED.get(path.name)
        for line, module in imported_modules(path):
            root = module.split(".")[0]
            if root in PACKAGES and root != own:
                assert not private_part(module), f"tests/{path.name}:{line} imports {module}"


@pytest.mark.parametrize("library", sorted(DRAWING_MODULES))
def test_drawing_libraries_are_imported_only_by_visualization_code(library):
    for _, path in sources():
        rel = str(path.relative_to(ROOT))
        if rel not in DRAWING_MODULES[library]:
            assert all(m.split(".")[0] != library for _, m in imported_modules(path)), rel


def test_the_tests_use_public_names_but_for_a_few_private_imports():
    """A private module named in a test's import: at most MAX_PRIVATE_TEST_IMPORTS of them."""
    private = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        if path.name == "test_imports.py":
            continue
        for line, module in imported_modules(path):
            root = module.split(".")[0]
            if root in PACKAGES and private_part(module) and not private_part(module.rsplit(".", 1)[0]):
                private.append(f"tests/{path.name}:{line} {module}")
    assert len(private) <= MAX_PRIVATE_TEST_IMPORTS, "\n".join(private)


@pytest.mark.parametrize("face", FACES)
def test_every_public_name_has_a_docstring(face):
    import importlib
    import inspect

    module = importlib.import_module(face)
    assert module.__doc__ and hasattr(module, "__all__"), face
    bare = [name for name in module.__all__ if (lambda v: (inspect.isfunction(v) or inspect.isclass(v)
                                                             or inspect.ismodule(v)) and not inspect.getdoc(v))(
        getattr(module, name))]
    assert not bare, f"{face}: no docstring for {bare}"


def test_the_scan_sees_a_private_import():
    """The checks above can fail: a private import of another package is found."""
    assert private_part("segment._validate") and private_part("sims._rollout.noise_seeds")
    assert not private_part("segment.internal") and not private_part("segment.sysid.STEP")


def test_a_command_that_never_fits_starts_without_the_fit():
    """The command line and a segment node, coordinator or recorder import neither
    identification nor optax (a tenth of a second of every such process's start): the fit's
    option names live apart from it, and ``segment`` imports the fit on first use."""
    import subprocess
    import sys

    import segment

    assert tuple(segment.MODELS) == segment.MODEL_NAMES  # the names the command line offers
    probe = ("import sys, tentacle.cli, tentacle.deploy\n"
             "tentacle.cli.build_parser()\n"
             "print(sorted(m for m in ('segment.sysid', 'segment._design', 'optax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
