"""The trained model back from the shipped split graphs, for work that needs it where the checkpoint is
not at hand (it is not in the repo; `scripts/rebuild-model.sh` makes it again in about 2 h).

`fast.py` rewrites a TrajectoryModel's weights into serving buffers, and `export.py` writes those as
the split graphs' initializers under the buffers' own names. This module undoes each rewrite:

  * BatchNorm was folded into the convolution before it: the recovered model carries the folded
    convolution and an identity BatchNorm (weight 1, bias 0, mean 0, variance 1 - eps). That is the
    same function in eval mode, not the same parametrisation for training with batch statistics;
  * the first layer's causal Toeplitz matrix (with the velocity channels and the input scaling folded
    in) is solved for its taps, by least squares in float64: exact up to float32 rounding;
  * the neighbour-offset term folded into the first VIAC convolution is solved for, by least squares;
  * the LSTM's two biases come back as their sum (bias_ih; bias_hh is zero);
  * everything else is a transpose, a reshape or the gates' reordering.

`recovered_matches` checks the result against the graphs it came from and against the test vectors the
original model wrote (`models/test_vectors.json`: the float64 outputs of the trained model itself).

    python -m deeptrack_train.recover models/deeptrack.onnx training/runs/recovered.pt
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from .interface import IFACE
from .model import POS_SCALE, VEL_SCALE, TCNBlock, TCNEncoder, TrajectoryModel, build


def _gate_order(H: int) -> torch.Tensor:
    """fast.py's gate order (i, f, o | g) as indices into torch's (i, f, g, o)."""
    return torch.cat([torch.arange(0, 2 * H), torch.arange(3 * H, 4 * H), torch.arange(2 * H, 3 * H)])


def _initializers(path: Path) -> dict[str, torch.Tensor]:
    g = onnx.load(str(path)).graph
    return {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in g.initializer}


def _metadata(path: Path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def _set(param: torch.Tensor, value: torch.Tensor) -> None:
    if tuple(param.shape) != tuple(value.shape):
        raise ValueError(f"shape {tuple(value.shape)} where the model has {tuple(param.shape)}")
    with torch.no_grad():
        param.copy_(value.to(param.dtype))


def _identity_bn(bn: torch.nn.BatchNorm1d) -> None:
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.zero_()
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)  # 1 / sqrt(var + eps) = 1


def _conv(conv: torch.nn.Conv1d, w: torch.Tensor, b: torch.Tensor, bn=None) -> None:
    _set(conv.weight, w)
    _set(conv.bias, b)
    if bn is not None:
        _identity_bn(bn)


def toeplitz_taps(m: torch.Tensor, cin: int, cout: int, k: int, d: int, pre: torch.Tensor | None) -> torch.Tensor:
    """Solves fast.ToeplitzConv's matrix `m` [T*c, T*cout] (c = cin, or the rows of `pre` / T) for the
    taps w [cout, cin, k]: each tap (ci, j) places a fixed 0/1 pattern in every output column block."""
    T = IFACE.hist_len
    basis = []
    for ci in range(cin):
        for j in range(k):
            p = torch.zeros(T, cin, T, dtype=torch.float64)
            for t in range(T):
                src = t - (k - 1 - j) * d
                if src >= 0:
                    p[src, ci, t] = 1.0
            p = p.reshape(T * cin, T)
            basis.append((pre.double() @ p if pre is not None else p).reshape(-1))
    a = torch.stack(basis, 1)  # [rows * T, cin * k]
    rhs = m.double().reshape(m.shape[0], T, cout).reshape(-1, cout)  # column (t, co) -> [rows * T, cout]
    w = torch.linalg.lstsq(a, rhs).solution  # [cin * k, cout]
    resid = (a @ w - rhs).abs().max().item()
    if resid > 1e-5 * max(1.0, rhs.abs().max().item()):
        raise ValueError(f"the first layer is not a causal convolution of this shape (residual {resid:.1e})")
    return w.t().reshape(cout, cin, k)


def _block(blk: TCNBlock, w: dict, prefix: str) -> None:
    def linear(name):  # CLLinear keeps w.t(); a pointwise convolution's weight is [out, in, 1]
        return w[f"{prefix}.{name}.w"].t().unsqueeze(2), w[f"{prefix}.{name}.b"]

    if isinstance(blk.body[0], torch.nn.Conv1d):  # separable: pw1, bn1, act, dw, bn2, act, pw2, bn3
        pw1, bn1, _, dw, bn2, _, pw2, bn3 = blk.body
        _conv(pw1, *linear("pw1"), bn1)
        _conv(dw.conv, w[f"{prefix}.dw.w"], w[f"{prefix}.dw.b"], bn2)
        _conv(pw2, *linear("pw2"), bn3)
    else:  # CLConv: rows ordered (tap, input channel)
        cc, bn = blk.body
        cout, cin, k = cc.conv.weight.shape
        taps = w[f"{prefix}.conv.w"].reshape(k, cin, cout).permute(2, 1, 0)
        _conv(cc.conv, taps, w[f"{prefix}.conv.b"], bn)
    if isinstance(blk.res, torch.nn.Conv1d):
        _conv(blk.res, *linear("res"))


def load_encoder(enc: TCNEncoder, w: dict[str, torch.Tensor]) -> None:
    """A FastEncoder's initializers (one encoder graph) -> the TCNEncoder's weights."""
    from .fast import _velocity_map

    conv, bn, _ = enc.h0
    cout, cin, k = conv.conv.weight.shape
    d = conv.conv.dilation[0]
    pre = _velocity_map(IFACE.hist_len) if enc.velocity_inputs else None
    taps = toeplitz_taps(w["h0.m"], cin, cout, k, d, pre)
    scale = torch.tensor([POS_SCALE] * 2 + [VEL_SCALE] * (cin - 2), dtype=torch.float64).view(1, -1, 1)
    _conv(conv.conv, (taps * scale).float(), w["h0.b"][:cout], bn)
    _block(enc.h1, w, "h1")
    _block(enc.h2, w, "h2")
    if enc.attention:
        c = enc.att_w.weight.shape[0]
        _set(enc.att_w.weight, w["att_w.w"].t())
        _set(enc.att_w.bias, w["att_w.b"])
        _set(enc.att_u.weight, w["att_u"].t())
        if "att_v" in w:  # [C, 1], a product's operand
            _set(enc.att_v.weight, w["att_v"].t())
            return
        # graphs before 2026-12-22: att_v[:, 0] constant-folded, the one unnamed [C] vector
        v = [t for n, t in w.items() if n.startswith("onnx::") and tuple(t.shape) == (c,)]
        if len(v) != 1:
            raise ValueError(f"expected one folded attention vector of {c}, found {len(v)}")
        _set(enc.att_v.weight, v[0].view(1, c))


def load_head(model: TrajectoryModel, w: dict[str, torch.Tensor]) -> None:
    """FastHead's initializers (the head graph) -> interaction, decoder, offset and calibration."""
    inter, lstm, op = model.inter, model.dec.lstm, model.dec.op
    o1, c = inter.conv1.weight.shape[:2]
    w1 = w["inter.w1"].reshape(3, 3, -1, o1)  # [lanes, cells, grid channels, 16]
    if model.nbr_offset is not None and w1.shape[2] == c + 3:
        _unfold_offset(model, w1[:, :, :c], w1[:, :, c:])
    elif model.nbr_offset is not None:  # graphs before 2026-12-22: the offset term on its own
        _set(model.nbr_offset.lin.weight, w["offset.w"].t() * POS_SCALE)
        _set(model.nbr_offset.lin.bias, w["offset.b"])
    _set(inter.conv1.weight, w1[:, :, :c].permute(3, 2, 1, 0))
    _set(inter.conv1.bias, w["inter.b1"])
    o2 = inter.conv2.weight.shape[0]
    _set(inter.conv2.weight, w["inter.w2"].reshape(3, o1, o2).permute(2, 1, 0).unsqueeze(3))
    _set(inter.conv2.bias, w["inter.b2"])
    _set(inter.ego.weight, w["inter.ego.w"].t())
    _set(inter.ego.bias, w["inter.ego.b"])
    H = lstm.hidden_size
    order = _gate_order(H)
    n_soc, n_pool = o2, 5
    w_soc = w["w_soc"].t().reshape(4 * H, n_pool, n_soc).permute(0, 2, 1).reshape(4 * H, -1)
    unorder = torch.empty_like(order)
    unorder[order] = torch.arange(4 * H)
    _set(lstm.weight_ih_l0, torch.cat([w["w_ego"].t(), w_soc], 1)[unorder])
    _set(lstm.bias_ih_l0, w["b_x"][unorder])
    _set(lstm.bias_hh_l0, torch.zeros(4 * H))
    _set(lstm.weight_hh_l0, w["w_hh"].t()[unorder])
    op_w, op_b = w["op_w"].t().clone(), w["op_b"].clone()
    op_w[:2] /= POS_SCALE
    op_b[:2] /= POS_SCALE
    _set(op.weight, op_w)
    _set(op.bias, op_b)
    _set(model.sigma_scale, w["sig_scale"].reshape(-1) / POS_SCALE)
    _set(model.sigma_floor, w["sig_floor2"].reshape(-1).clamp(min=0).sqrt())


def _unfold_offset(model: TrajectoryModel, w1: torch.Tensor, folded: torch.Tensor) -> None:
    """fast.FastVIAC folds the offset term A [3, C] ((dx, dy, 1) -> C) into the first convolution:
    folded = A @ w1 for each of the 9 (lane, cell) blocks. Stacked, A @ [C, 9*16] = [3, 9*16]: solved
    by least squares in float64, exact up to float32 rounding when the stacked w1 has rank C."""
    c, o1 = w1.shape[2], w1.shape[3]
    wcat = w1.double().permute(2, 0, 1, 3).reshape(c, 9 * o1)
    acat = folded.double().permute(2, 0, 1, 3).reshape(3, 9 * o1)
    a = torch.linalg.lstsq(wcat.t(), acat.t()).solution.t()  # [3, C]
    resid = (a @ wcat - acat).abs().max().item()
    if resid > 1e-4 * max(1.0, acat.abs().max().item()):
        raise ValueError(f"the folded offset term does not solve (residual {resid:.1e})")
    _set(model.nbr_offset.lin.weight, (a[:2].t() * POS_SCALE).float())
    _set(model.nbr_offset.lin.bias, a[2].float())


def recover(dense_path: Path) -> tuple[TrajectoryModel, dict]:
    """The TrajectoryModel whose fast export the split graphs beside `dense_path` are, and its
    model_config."""
    meta = _metadata(dense_path)
    if meta.get("graph_form", "fast") != "fast":
        raise ValueError(f"{dense_path}: graph_form {meta['graph_form']!r}; this reads the fast form")
    mc = json.loads(meta["model_config"])
    model = build("deeptrack", **{k: v for k, v in mc.items() if k != "extra"})
    from .export import part_path

    load_encoder(model.ego_enc, _initializers(part_path(dense_path, "ego_encoder")))
    load_encoder(model.nbr_enc, _initializers(part_path(dense_path, "nbr_encoder")))
    load_head(model, _initializers(part_path(dense_path, "head")))
    model.eval()
    return model, mc


def inputs_of_test_vectors(dense_path: Path) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The dense inputs (ego, nbr, mask) of the test vectors beside `dense_path`, and their float64
    predictions."""
    tv = json.loads(dense_path.with_name("test_vectors.json").read_text())
    n = len(tv["cases"])
    ego = np.array([c["ego_hist"] for c in tv["cases"]], np.float32)
    nbr = np.zeros((n, IFACE.n_slots, IFACE.hist_len, 2), np.float32)
    mask = np.zeros((n, IFACE.n_slots), np.float32)
    for i, c in enumerate(tv["cases"]):
        for s, h in c["nbr"].items():
            nbr[i, int(s)], mask[i, int(s)] = h, 1.0
    return (ego, nbr, mask), np.array([c["pred"] for c in tv["cases"]], np.float64)


def recovered_matches(model: TrajectoryModel, dense_path: Path) -> dict[str, float]:
    """Max |difference| in metres of the recovered model (model.py's own forward, float64) against
    the test vectors beside `dense_path` (the original model's float64 outputs) and against the
    shipped dense graph in onnxruntime on the same inputs, and the tolerance they must meet."""
    from .export import run_ort

    tv = json.loads(dense_path.with_name("test_vectors.json").read_text())
    (ego, nbr, mask), want = inputs_of_test_vectors(dense_path)
    n = len(want)
    m64 = copy.deepcopy(model).double()
    with torch.no_grad():
        got = m64(*(torch.from_numpy(x).double() for x in (ego, nbr, mask))).numpy()
    onnx_out = run_ort(dense_path, ego, nbr, mask)
    # as exact as the shipped export itself: within 2x its own error against the float64 model (export.py)
    tol = max(1e-5, 2 * tv["max_abs_diff_ort_torch64"])
    return {"test_vectors": float(np.abs(got - want).max()), "dense_graph": float(np.abs(got - onnx_out).max()),
            "cases": n, "tolerance": tol}  # fmt: skip


def save(model: TrajectoryModel, mc: dict, source: Path, out: Path) -> None:
    """A checkpoint `train.load_ckpt` reads, marked as recovered."""
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "model_config": mc, "kind": "deeptrack",
                "recovered_from": {"path": str(source), "sha256": digest,
                                   "model_version": _metadata(source).get("model_version")}}, out)  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("onnx", type=Path, help="the dense graph; its split graphs lie beside it")
    p.add_argument("out", type=Path, help="checkpoint to write")
    a = p.parse_args(argv)
    model, mc = recover(a.onnx)
    diff = recovered_matches(model, a.onnx)
    print(f"[recover] {a.onnx}: against the original model's test vectors max |diff| "
          f"{diff['test_vectors']:.1e} m over {diff['cases']} cases; against the dense graph "
          f"{diff['dense_graph']:.1e} m")  # fmt: skip
    if max(diff["test_vectors"], diff["dense_graph"]) > diff["tolerance"]:
        raise SystemExit("the recovered model does not compute the shipped function")
    save(model, mc, a.onnx, a.out)
    print(f"[recover] wrote {a.out}")


if __name__ == "__main__":
    main()
