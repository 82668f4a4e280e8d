"""Serving forms of a trained model: the same function in the shapes tract runs fastest.

`model.py` is the readable, trainable model. This module rewrites its weights, without changing the
function (tests/test_fast.py checks equality), into graphs made of channels-last matrix products:

  * BatchNorm folded into the preceding convolution; the input scaling folded into the first layer;
  * the first convolution (2 input channels, 8 taps) as one product with its causal Toeplitz matrix
    on the flattened history; pointwise convolutions as products on [N*T, C];
  * depthwise convolutions as grouped convolutions (tract's depthwise kernel beats shifted products);
  * the VIAC grid convolutions as products over slices of the [B, 3, 13, C] grid, max-pool by slices;
    the scene-level variant's neighbour-offset term (linear) folded into the first of them;
  * the attention's scores as products, its repeated term stacked to the full shape;
  * the decoder's input projection W_ih·z computed once instead of at each of the 25 steps (the
    input is the same at every step), and the LSTM unrolled with gates reordered (i, f, o | g) so
    one sigmoid and one tanh cover them, sliced after a reshape to [B, 4, H].

docs/benchmarks.md times these graphs against the reference export (`export.py --form reference`)
in tract and onnxruntime, and says how the forms were chosen.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .interface import IFACE
from .model import (
    KIN_POINTS,
    POS_SCALE,
    VEL_SCALE,
    VIAC,
    TCNBlock,
    TCNEncoder,
    TrajectoryModel,
    horizon_times,
    ls_slope_weights,
)  # fmt: skip


def _act(name: str):
    return {"relu": F.relu, "relu6": F.relu6, "swish": F.silu}[name]


def fold_bn(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv1d followed by eval-mode BatchNorm1d -> one convolution's (weight, bias)."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = conv.weight * s.view(-1, *([1] * (conv.weight.dim() - 1)))
    b = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    return w.detach().clone(), ((b - bn.running_mean) * s + bn.bias).detach().clone()


def _shifted(x: torch.Tensor, k: int, d: int) -> list[torch.Tensor]:
    """Causal taps of x [N, T, C]: k views of x shifted right by (k-1-j)*d steps (zero padded)."""
    T = x.shape[1]
    pad = (k - 1) * d
    xp = F.pad(x, (0, 0, pad, 0)) if pad else x
    return [xp[:, j * d:j * d + T, :] for j in range(k)]


class CLConv(nn.Module):
    """Causal standard convolution, channels-last: im2col over the taps, one matrix product."""

    def __init__(self, w: torch.Tensor, b: torch.Tensor, d: int):
        super().__init__()
        cout, cin, k = w.shape
        self.k, self.d = k, d
        # rows ordered (tap j, input channel c) to match torch.cat of the shifted views
        self.register_buffer("w", w.permute(2, 1, 0).reshape(k * cin, cout).contiguous())
        self.register_buffer("b", b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        taps = _shifted(x, self.k, self.d)
        cols = torch.cat(taps, -1) if self.k > 1 else taps[0]
        return cols @ self.w + self.b


class ToeplitzConv(nn.Module):
    """Causal convolution of a short sequence as one product: [N, T, Cin] -> [N, T, Cout] through the
    [T*Cin, T*Cout] matrix that applies the taps at every step (the first layer has Cin = 2, where a
    product per tap would be a K=2 matrix product, which tract runs slowly)."""

    def __init__(self, w: torch.Tensor, b: torch.Tensor, d: int, T: int, pre: torch.Tensor | None = None):
        """`pre` [T*c, T*Cin]: a linear map applied to the flattened input first, folded into the matrix
        (the input then has c channels)."""
        super().__init__()
        cout, cin, k = w.shape
        m = torch.zeros(T, cin, T, cout, dtype=w.dtype)
        for t in range(T):
            for j in range(k):
                src = t - (k - 1 - j) * d
                if src >= 0:
                    m[src, :, t, :] += w[:, :, j].t()
        m = m.reshape(T * cin, T * cout)
        if pre is not None:
            m = (pre.double() @ m.double()).to(w.dtype)
            cin = pre.shape[0] // T
        self.register_buffer("m", m)
        self.register_buffer("b", b.repeat(T))
        self.T, self.cin, self.cout = T, cin, cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.reshape(-1, self.T * self.cin) @ self.m + self.b).reshape(-1, self.T, self.cout)


def _velocity_map(T: int) -> torch.Tensor:
    """[T*2, T*4]: flattened positions [T, 2] -> flattened (positions, model.velocity_channels) [T, 4]."""
    m = torch.zeros(T, 2, T, 4, dtype=torch.float64)
    for t in range(T):
        for c in range(2):
            m[t, c, t, c] = 1.0
            a, b = (t, t - 1) if t > 0 else (1, 0)  # step 0 repeats step 1's difference
            m[a, c, t, 2 + c] += 1.0 / IFACE.dt_s
            m[b, c, t, 2 + c] -= 1.0 / IFACE.dt_s
    return m.reshape(T * 2, T * 4)


class CLDepthwise(nn.Module):
    """Causal depthwise convolution on channels-last input, as a grouped convolution (transposed in
    and out: measured faster in tract than a weighted sum of shifted views)."""

    def __init__(self, w: torch.Tensor, b: torch.Tensor, d: int):
        super().__init__()
        c, _, k = w.shape
        self.k, self.d = k, d
        self.register_buffer("w", w.contiguous())  # [C, 1, k]
        self.register_buffer("b", b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.pad(x.transpose(1, 2), ((self.k - 1) * self.d, 0))
        return F.conv1d(y, self.w, self.b, dilation=self.d, groups=self.w.shape[0]).transpose(1, 2)


class CLLinear(nn.Module):
    """A linear layer (or pointwise convolution) on [..., C]; 3-d input is flattened to [N*T, C]."""

    def __init__(self, w: torch.Tensor, b: torch.Tensor | None):
        super().__init__()
        self.register_buffer("w", w.t().contiguous())
        self.register_buffer("b", b if b is not None else torch.zeros(w.shape[0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 3:
            T, C = x.shape[1], x.shape[2]
            return (x.reshape(-1, C) @ self.w + self.b).reshape(-1, T, self.w.shape[1])
        return x @ self.w + self.b


def _pointwise(conv: nn.Conv1d, bn: nn.BatchNorm1d | None = None) -> CLLinear:
    w, b = fold_bn(conv, bn) if bn is not None else (conv.weight.detach(), conv.bias.detach())
    return CLLinear(w[:, :, 0], b)


class FastBlock(nn.Module):
    def __init__(self, blk: TCNBlock, act: str, separable: bool):
        super().__init__()
        self.act = _act(act)
        self.separable = separable
        if separable:
            pw1, bn1, _, dw, bn2, _, pw2, bn3 = blk.body
            self.pw1 = _pointwise(pw1, bn1)
            self.dw = CLDepthwise(*fold_bn(dw.conv, bn2), dw.conv.dilation[0])
            self.pw2 = _pointwise(pw2, bn3)
        else:
            cc, bn = blk.body
            self.conv = CLConv(*fold_bn(cc.conv, bn), cc.conv.dilation[0])
        self.res = _pointwise(blk.res) if isinstance(blk.res, nn.Conv1d) else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.separable:
            y = self.pw2(self.act(self.dw(self.act(self.pw1(x)))))
        else:
            y = self.conv(x)
        return self.act(y + (self.res(x) if self.res is not None else x))


class FastEncoder(nn.Module):
    """TCNEncoder, channels-last: [N, 16, 2] metres -> [N, C]."""

    def __init__(self, enc: TCNEncoder, cfg: dict):
        super().__init__()
        self.act = _act(cfg["activation"])
        conv, bn, _ = enc.h0
        w, b = fold_bn(conv.conv, bn)
        T = IFACE.hist_len
        if enc.velocity_inputs:
            # the velocity channels are a linear function of the positions: fold them into the matrix
            w = torch.cat([w[:, :2] / POS_SCALE, w[:, 2:] / VEL_SCALE], 1)
            self.h0 = ToeplitzConv(w, b, conv.conv.dilation[0], T, pre=_velocity_map(T))
        else:
            self.h0 = ToeplitzConv(w / POS_SCALE, b, conv.conv.dilation[0], T)  # scaling folded in
        self.kinematic = enc.kinematic
        if enc.kinematic:
            self.register_buffer("kin_w", (ls_slope_weights() / VEL_SCALE).to(w.dtype).view(1, -1, 1))
        self.h1 = FastBlock(enc.h1, cfg["activation"], cfg["separable"])
        self.h2 = FastBlock(enc.h2, cfg["activation"], cfg["separable"])
        self.attention = enc.attention
        if enc.attention:
            self.att_w = CLLinear(enc.att_w.weight.detach(), enc.att_w.bias.detach())
            self.register_buffer("att_u", enc.att_u.weight.detach().t().contiguous())
            self.register_buffer("att_v", enc.att_v.weight.detach().t().contiguous())  # [C, 1]

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        h = self.h2(self.h1(self.act(self.h0(hist))))  # [N, T, C]
        last = h[:, -1, :]
        if self.attention:
            # u repeated by stacking, not broadcast: tract adds equal shapes with its fast kernel and
            # a broadcast over the middle axis with a generic loop; the scores as a product with v
            u = last @ self.att_u
            z = torch.tanh(self.att_w(h) + torch.stack([u] * h.shape[1], 1))
            a = torch.softmax(z @ self.att_v, dim=1)  # [N, T, 1]
            last = (a * h).sum(1)
        if self.kinematic:
            last = torch.cat([last, (hist[:, -KIN_POINTS:, :] * self.kin_w).sum(1)], 1)
        return last


class FastVIAC(nn.Module):
    """VIAC on a channels-last grid [B, 39, C] (slot = lane*13 + cell); output in the order the
    decoder's folded input weights expect (see FastHead)."""

    def __init__(self, inter: VIAC, offset: CLLinear | None = None):
        """With `offset` (the scene-level variant's linear offset term, added to every occupied slot's
        encoding before the convolution), its grid has three more channels, (dx, dy, 1) times the
        mask, and the term is folded into the first convolution's weights (it is linear)."""
        super().__init__()
        w1, b1 = inter.conv1.weight.detach(), inter.conv1.bias.detach()  # [16, C, 3 cells, 3 lanes]
        o1, c = w1.shape[:2]
        # cols = cat over (lane l, cell offset i) of grid[:, l, i:i+11, :] -> rows (l, i, c)
        w1 = w1.permute(3, 2, 1, 0)  # [lanes, cells, C, 16]
        if offset is not None:
            aux = torch.cat([offset.w, offset.b.unsqueeze(0)]).to(w1.dtype)  # [3, C]: (dx, dy, 1) -> C
            w1 = torch.cat([w1, torch.einsum("ac,lico->liao", aux.double(), w1.double()).to(w1.dtype)], 2)
        self.register_buffer("w1", w1.reshape(-1, o1).contiguous())
        self.register_buffer("b1", b1)
        w2, b2 = inter.conv2.weight.detach(), inter.conv2.bias.detach()  # [16, 16, 3, 1]
        self.register_buffer("w2", w2[..., 0].permute(2, 1, 0).reshape(-1, w2.shape[0]).contiguous())
        self.register_buffer("b2", b2)
        self.ego = CLLinear(inter.ego.weight.detach(), inter.ego.bias.detach())
        self.lanes, self.cells = IFACE.grid_lanes, IFACE.grid_cells

    def forward(self, ego: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, C = grid.shape
        g = grid.reshape(B, self.lanes, self.cells, C)
        n1 = self.cells - 2
        cols = torch.cat([g[:, lane, i:i + n1, :] for lane in range(self.lanes) for i in range(3)], -1)
        y = F.leaky_relu(cols @ self.w1 + self.b1, 0.1)  # [B, 11, 16]
        n2 = n1 - 2
        y = F.leaky_relu(torch.cat([y[:, i:i + n2, :] for i in range(3)], -1) @ self.w2 + self.b2, 0.1)
        # MaxPool2d((2, 1), padding=(1, 0)) over 9 cells -> 5: [0], max(1,2), max(3,4), ...
        pairs = y[:, 1:, :].reshape(B, (n2 - 1) // 2, 2, -1)
        pooled = torch.cat([y[:, :1, :], torch.maximum(pairs[:, :, 0], pairs[:, :, 1])], 1)  # [B, 5, 16]
        return F.leaky_relu(self.ego(ego), 0.1), pooled.reshape(B, -1)


class FastHead(nn.Module):
    """Interaction + decoder: (ego encoding, grid of neighbour encodings, mask) -> [B, 25, 5]."""

    def __init__(self, model: TrajectoryModel):
        super().__init__()
        assert isinstance(model.inter, VIAC), "serving forms cover the VIAC interaction"
        self.own = model.nbr_offset is not None
        offset = None
        if self.own:
            offset = CLLinear(model.nbr_offset.lin.weight.detach() / POS_SCALE, model.nbr_offset.lin.bias.detach())
        self.inter = FastVIAC(model.inter, offset)
        lstm = model.dec.lstm
        H = lstm.hidden_size
        # gate rows of torch's LSTM are (i, f, g, o); reorder to (i, f, o, g)
        order = torch.cat([torch.arange(0, 2 * H), torch.arange(3 * H, 4 * H), torch.arange(2 * H, 3 * H)])
        w_ih = lstm.weight_ih_l0.detach()[order]  # [4H, D]; D = ego_dense + 16*5 (torch order c*5 + i)
        e = model.inter.ego.out_features
        n_soc, n_pool = model.inter.conv2.out_channels, 5
        w_soc = w_ih[:, e:].reshape(4 * H, n_soc, n_pool).permute(0, 2, 1).reshape(4 * H, -1)  # (i, c)
        self.register_buffer("w_ego", w_ih[:, :e].t().contiguous())
        self.register_buffer("w_soc", w_soc.t().contiguous())
        self.register_buffer("b_x", (lstm.bias_ih_l0 + lstm.bias_hh_l0).detach()[order])
        self.register_buffer("w_hh", lstm.weight_hh_l0.detach()[order].t().contiguous())
        op_w, op_b = model.dec.op.weight.detach().clone(), model.dec.op.bias.detach().clone()
        op_w[:2] *= POS_SCALE  # mu in metres straight out of the product
        op_b[:2] *= POS_SCALE
        self.register_buffer("op_w", op_w.t().contiguous())
        self.register_buffer("op_b", op_b)
        self.H = H
        self.register_buffer("sig_scale", (model.sigma_scale.detach() * POS_SCALE).view(1, -1, 1).clone())
        self.register_buffer("sig_floor2", (model.sigma_floor.detach() ** 2).view(1, -1, 1).clone())
        self.kinematic = model.kinematic
        if model.kinematic:  # mu = v * t + residual, v = the ego encoding's last two channels
            self.register_buffer("kin_t", (horizon_times(torch.float64) * VEL_SCALE).to(op_w.dtype).view(1, -1, 1))

    def forward(self, ego_enc: torch.Tensor, grid: torch.Tensor, mask: torch.Tensor,
                offset: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """With the offset term (scene-level variant) `grid` must be zero at empty slots (the daemon
        and `export.run_parts` build it so; FastModel masks it): only the offset channels are masked."""
        m = mask.unsqueeze(2)
        grid = torch.cat([grid, offset * m, m], -1) if self.own else grid * m
        ego_d, soc = self.inter(ego_enc, grid)
        gx = ego_d @ self.w_ego + soc @ self.w_soc + self.b_x  # the input projection, once
        H = self.H
        hs = []
        h = c = None
        for _ in range(IFACE.fut_len):
            # [B, 4, H]: sliced after a reshape, the gates keep one recurrent product a step (tract
            # pushes slices of a product's output up into its weights: four products of H columns)
            gates = (gx if h is None else gx + h @ self.w_hh).reshape(-1, 4, H)
            s = torch.sigmoid(gates[:, :3])
            g = torch.tanh(gates[:, 3])
            i, f, o = s[:, 0], s[:, 1], s[:, 2]
            c = i * g if c is None else f * c + i * g
            h = o * torch.tanh(c)
            hs.append(h)
        out = torch.stack(hs, 1) @ self.op_w + self.op_b  # [B, 25, 5]
        sig = torch.exp(out[..., 2:4].clamp(-8.0, 6.0)) * self.sig_scale
        sig = torch.sqrt(sig * sig + self.sig_floor2)
        rho = torch.tanh(out[..., 4:5]) * 0.999
        mu = out[..., 0:2]
        if self.kinematic:
            mu = mu + ego_enc[:, -2:].unsqueeze(1) * self.kin_t
        return torch.cat([mu, sig, rho], -1)


class FastNbrEncoder(nn.Module):
    """Neighbour encoder as the split graph runs it: ego frame -> encoding; own frame -> encoding of
    the own-frame history (the offset term is added in the head)."""

    def __init__(self, model: TrajectoryModel):
        super().__init__()
        self.enc = FastEncoder(model.nbr_enc, model.config)

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        return self.enc(hist)


class FastModel(nn.Module):
    """Dense interface (ego [B,16,2], nbr [B,39,16,2], mask [B,39]) built from the serving forms."""

    def __init__(self, model: TrajectoryModel):
        super().__init__()
        self.ego = FastEncoder(model.ego_enc, model.config)
        self.nbr = FastEncoder(model.nbr_enc, model.config)
        self.head = FastHead(model)
        self.own = model.nbr_offset is not None

    def forward(self, ego: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B = ego.shape[0]
        flat = nbr.reshape(B * IFACE.n_slots, IFACE.hist_len, 2)
        off = flat[:, -1, :]
        if self.own:
            flat = flat - off.unsqueeze(1)
        n = self.nbr(flat).view(B, IFACE.n_slots, -1)
        if self.own:  # the head takes empty slots as zero
            n = n * mask.unsqueeze(2)
        return self.head(self.ego(ego), n, mask, off.view(B, IFACE.n_slots, 2) if self.own else None)
