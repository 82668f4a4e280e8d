"""The shipped model exported again in the current serving forms (`fast.py`), its metadata and test
vectors unchanged: for a change of graph form that keeps the function, where the training checkpoint
is not at hand (`recover.py` reads the model back from the graphs).

    python -m deeptrack_train.reexport models/deeptrack.onnx

Checks, and refuses to leave new graphs behind unless they hold: the recovered model against the
test vectors (the original model's float64 outputs); the new dense graph and the new split graphs,
run as the daemon runs them, against the same test vectors; and the new graphs against the old ones
on random inputs. The tolerance is export.py's (twice the shipped export's own error) plus the
recovered model's own error: the new graphs carry the recovered weights.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .export import PARTS, export_onnx, export_parts, part_path, random_inputs, run_ort, run_parts_ort
from .recover import _metadata, inputs_of_test_vectors, recover, recovered_matches


def _graphs(dense: Path) -> list[Path]:
    return [dense] + [part_path(dense, p) for p in PARTS]


def _relative(got: np.ndarray, want: np.ndarray) -> float:
    """Max difference relative to the value: random histories drive sigma far out (tens of metres)."""
    return float((np.abs(got - want) / np.maximum(1.0, np.abs(want))).max())


def reexport(dense: Path) -> dict[str, float]:
    """Exports the model of `dense` (and its split graphs) again in place; returns the checks."""
    model, _ = recover(dense)
    before = recovered_matches(model, dense)
    if max(before["test_vectors"], before["dense_graph"]) > before["tolerance"]:
        raise SystemExit(f"{dense}: the recovered model does not compute the shipped function ({before})")
    rand = random_inputs(32, seed=11)
    old_dense, old_split = run_ort(dense, *rand), run_parts_ort(dense, *rand)
    md = _metadata(dense)
    with tempfile.TemporaryDirectory() as tmp:
        new = Path(tmp) / dense.name
        shutil.copy(dense.with_name("test_vectors.json"), new.with_name("test_vectors.json"))
        export_onnx(model, new, md)
        export_parts(model, new, md)
        inputs, want = inputs_of_test_vectors(new)
        checks = {
            "recovered_vs_test_vectors": before["test_vectors"],
            "dense_vs_test_vectors": float(np.abs(run_ort(new, *inputs) - want).max()),
            "split_vs_test_vectors": float(np.abs(run_parts_ort(new, *inputs) - want).max()),
            "dense_vs_old_relative": _relative(run_ort(new, *rand), old_dense),
            "split_vs_old_relative": _relative(run_parts_ort(new, *rand), old_split),
            # the new graphs carry the recovered weights: their error may add to the export's own
            "tolerance": before["tolerance"] + before["test_vectors"],
        }  # fmt: skip
        tol = checks["tolerance"]
        bad = [k for k in ("dense_vs_test_vectors", "split_vs_test_vectors") if checks[k] > tol]
        bad += [k for k in ("dense_vs_old_relative", "split_vs_old_relative") if checks[k] > 1e-4]
        if bad:
            raise SystemExit(f"{dense}: the new graphs are not the shipped function ({bad}: {checks})")
        for src, dst in zip(_graphs(new), _graphs(dense), strict=True):
            shutil.copy(src, dst)
    return checks


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("onnx", type=Path, nargs="+", help="dense graphs; their split graphs lie beside them")
    for dense in p.parse_args(argv).onnx:
        checks = reexport(dense)
        print(f"[reexport] {dense}: " + ", ".join(f"{k} {v:.1e}" for k, v in checks.items()))


if __name__ == "__main__":
    main()
