"""Issue 15 item 5: one K-error function, one list of methods, one list of meshes (the length of
the functions is pinned by tests/test_function_length.py)."""

import ast
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted((ROOT / "sfmcal").rglob("*.py")) + sorted((ROOT / "pipeline").rglob("*.py"))


def _trees():
    for path in MODULES:
        yield path.relative_to(ROOT).as_posix(), ast.parse(path.read_text(encoding="utf-8"))


def test_the_seed_k_error_is_defined_once_and_everyone_uses_it():
    from pipeline import ground_truth_errors
    from pipeline.experiments import paper
    from sfmcal.linalg import frobenius_error

    defined = [(p, n.lineno) for p, t in _trees() for n in ast.walk(t)
               if isinstance(n, ast.FunctionDef) and n.name in ("frobenius_error", "k_error", "K_error")]
    assert defined == [("sfmcal/linalg.py", defined[0][1])]
    assert ground_truth_errors.frobenius_error is frobenius_error and paper.frobenius_error is frobenius_error
    K = np.array([[800.0, 0.5, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]])
    assert frobenius_error(K, 3.0 * K) < 1e-15
    K2 = K.copy()
    K2[0, 0] = 810.0
    a, b = K / np.linalg.norm(K), K2 / np.linalg.norm(K2)
    assert frobenius_error(K, K2) == float(np.linalg.norm(a - b)) and frobenius_error(K2, K) == frobenius_error(K, K2)
    assert np.isnan(frobenius_error(K, np.full((3, 3), np.nan)))


def test_one_list_of_methods_and_one_of_meshes():
    from pipeline import cli, mesh, run
    from pipeline.choices import MESHES
    from sfmcal.calibrate import METHODS

    assert run.METHODS is METHODS and cli.METHODS is METHODS
    assert run.MESHES is MESHES and mesh.MESH_METHODS is MESHES
    literals = [(p, n.lineno) for p, t in _trees() for n in ast.walk(t) if isinstance(n, ast.Tuple)
                and all(isinstance(e, ast.Constant) for e in n.elts)
                and tuple(e.value for e in n.elts) in (METHODS, MESHES)]
    assert sorted(p for p, _ in literals) == ["pipeline/choices.py", "sfmcal/calibrate.py"]

