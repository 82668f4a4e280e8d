"""DeepTrack (Katariya et al., IEEE T-ITS 2022) and the CS-LSTM baseline (Deo & Trivedi, 2018).

Both take an ego history, the histories of the neighbours in the 13x3 grid, and return, for each of the
25 future steps, a bivariate Gaussian (mu_x, mu_y, sigma_x, sigma_y, rho) relative to the ego at t0.

Two equivalent input forms share one set of weights:
  * sparse (training): only occupied neighbour slots are encoded, then scattered into the grid;
  * dense (export): all 39 slots are encoded and multiplied by the occupancy mask.
`tests/test_model.py` checks that they agree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .interface import IFACE

POS_SCALE = 10.0  # metres per model unit: keeps inputs and outputs O(1)
VEL_SCALE = 10.0  # m/s per model unit
KIN_POINTS = 2  # the kinematic prior's velocity: from the last two history points (measured best, evaluate.py)


def ls_slope_weights(n: int = KIN_POINTS, dt: float = IFACE.dt_s) -> torch.Tensor:
    """w with v = sum_i w_i p_i: the least-squares slope through the last n points (n = 2: the last
    difference; the weights sum to 0, so the velocity does not depend on the frame's origin)."""
    t = torch.arange(n, dtype=torch.float64) * dt
    tc = t - t.mean()
    return tc / (tc**2).sum()  # float64; callers cast


def kinematic_velocity(hist: torch.Tensor) -> torch.Tensor:
    """[N, T, 2] history -> [N, 2] velocity (m/s) of the constant-velocity prior."""
    w = ls_slope_weights().to(hist.dtype)
    return (hist[:, -KIN_POINTS:, :] * w.view(1, -1, 1)).sum(1)


def horizon_times(dtype=torch.float32) -> torch.Tensor:
    """[25] seconds after t0 of the future points."""
    return torch.arange(1, IFACE.fut_len + 1, dtype=dtype) * IFACE.dt_s


NOISE_UNIT_M = 0.01  # the tracker noise level's unit: a centimetre of third difference


def noise_channels(hist: torch.Tensor) -> torch.Tensor:
    """[N, T, 2] history -> [N, 2] its tracker noise level per axis, log(1 + rms / 1 cm) of the third
    differences: white position error sigma gives sigma * sqrt(20), where smooth motion and a smooth
    drift give almost none (what each data set reads: models/README.md, "The noise level told"). The
    network reads from it how far to trust the history's accelerations (issue 22: "give the network
    the noise level it can estimate from its own history")."""
    d3 = hist[:, 3:, :] - 3 * hist[:, 2:-1, :] + 3 * hist[:, 1:-2, :] - hist[:, :-3, :]
    return torch.log1p(torch.sqrt((d3 * d3).mean(1) + 1e-12) / NOISE_UNIT_M)


def velocity_channels(hist: torch.Tensor) -> torch.Tensor:
    """[N, T, 2] positions -> [N, T, 2] finite-difference velocities (m/s); the first step repeats the
    second, so the channels are a fixed linear function of the history (fast.py folds them)."""
    d = (hist[:, 1:, :] - hist[:, :-1, :]) / IFACE.dt_s
    return torch.cat([d[:, :1, :], d], 1)


@dataclass
class DeepTrackConfig:
    features: tuple[int, int, int] = (32, 16, 64)
    dilation: tuple[int, int, int] = (1, 2, 4)
    kernel: tuple[int, int, int] = (8, 4, 2)
    separable: bool = True  # H1/H2 pointwise -> depthwise -> pointwise, else one standard conv
    activation: str = "relu"  # relu | relu6 | swish
    attention: bool = True  # additive temporal attention over the encoder's time steps
    interaction: str = "viac"  # viac (paper text: conv grid + max-pool) | attention (paper code)
    ego_dense: int = 32
    soc_conv: tuple[int, int] = (16, 16)
    decoder_hidden: int = 64
    # "ego": neighbour histories are encoded relative to the ego at t0 (the paper); "own": each history
    # relative to its own position at t0, the offset to the ego added after the encoder (scene-level
    # variant: the daemon then encodes every vehicle once per tick instead of once per (ego, slot) pair)
    nbr_frame: str = "ego"
    # residual formulation: the decoder predicts the offset from a constant-velocity prior (velocity
    # from the last two history points), and every encoding carries that velocity, so an untrained
    # or out-of-distribution residual degrades towards constant velocity, not towards nonsense
    kinematic_prior: bool = False
    velocity_inputs: bool = False  # the TCN also sees finite-difference velocities (normalised)
    # the decoder also reads the ego history's tracker noise level (`noise_channels`), which rides
    # in the ego encoding just before the prior's velocity; the neighbour encodings do not carry it
    noise_input: bool = False
    name: str = "deeptrack"


# The paper's variants as configs. The paper's tables give these as combinations of feature widths,
# dilations, kernels, separable/normal convolution, activation and attention; DT0* is the full model
# with normal convolutions. Our reading of them, kept small on purpose:
VARIANTS: dict[str, DeepTrackConfig] = {
    "DT0*": DeepTrackConfig(separable=False, name="DT0*"),
    "DT1": DeepTrackConfig(name="DT1"),
    "DT2": DeepTrackConfig(activation="relu6", name="DT2"),
    "DT3": DeepTrackConfig(activation="swish", name="DT3"),
    "DT4": DeepTrackConfig(attention=False, name="DT4"),
    "DT5": DeepTrackConfig(features=(32, 32, 64), kernel=(4, 4, 2), name="DT5"),
    "DT6": DeepTrackConfig(interaction="attention", name="DT6"),
}


def _act(name: str) -> nn.Module:
    return {"relu": nn.ReLU(), "relu6": nn.ReLU6(), "swish": nn.SiLU()}[name]


class CausalConv(nn.Module):
    """Conv1d with left padding so that the output keeps the input's length (causal)."""

    def __init__(self, cin: int, cout: int, k: int, d: int = 1, groups: int = 1):
        super().__init__()
        self.pad = (k - 1) * d
        self.conv = nn.Conv1d(cin, cout, k, dilation=d, groups=groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (self.pad, 0)))


class TCNBlock(nn.Module):
    """H1/H2: pointwise -> depthwise (dilated) -> pointwise, BatchNorm, activation, residual."""

    def __init__(self, cin: int, cout: int, k: int, d: int, separable: bool, act: str):
        super().__init__()
        if separable:
            self.body = nn.Sequential(
                nn.Conv1d(cin, cout, 1), nn.BatchNorm1d(cout), _act(act),
                CausalConv(cout, cout, k, d, groups=cout), nn.BatchNorm1d(cout), _act(act),
                nn.Conv1d(cout, cout, 1), nn.BatchNorm1d(cout),
            )  # fmt: skip
        else:
            self.body = nn.Sequential(CausalConv(cin, cout, k, d), nn.BatchNorm1d(cout))
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.act = _act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.res(x))


class TCNEncoder(nn.Module):
    """[N, T, 2] history -> [N, C] encoding (H0 standard conv, H1, H2, temporal attention)."""

    def __init__(self, cfg: DeepTrackConfig, noise: bool = False):
        super().__init__()
        f, d, k = cfg.features, cfg.dilation, cfg.kernel
        self.noise = noise
        self.velocity_inputs = cfg.velocity_inputs
        self.kinematic = cfg.kinematic_prior
        cin = 4 if cfg.velocity_inputs else 2
        self.h0 = nn.Sequential(CausalConv(cin, f[0], k[0], d[0]), nn.BatchNorm1d(f[0]), _act(cfg.activation))
        self.h1 = TCNBlock(f[0], f[1], k[1], d[1], cfg.separable, cfg.activation)
        self.h2 = TCNBlock(f[1], f[2], k[2], d[2], cfg.separable, cfg.activation)
        self.attention = cfg.attention
        c = f[2]
        if cfg.attention:
            self.att_w = nn.Linear(c, c)
            self.att_u = nn.Linear(c, c, bias=False)
            self.att_v = nn.Linear(c, 1, bias=False)
        self.out_dim = c + (2 if cfg.kinematic_prior else 0) + (2 if noise else 0)

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        x = hist / POS_SCALE
        if self.velocity_inputs:
            x = torch.cat([x, velocity_channels(hist) / VEL_SCALE], -1)
        h = self.h2(self.h1(self.h0(x.transpose(1, 2))))  # [N, C, T]
        h = h.transpose(1, 2)  # [N, T, C]
        last = h[:, -1, :]
        if self.attention:
            e = self.att_v(torch.tanh(self.att_w(h) + self.att_u(last).unsqueeze(1)))  # [N, T, 1]
            a = torch.softmax(e, dim=1)
            last = (a * h).sum(1)
        if self.noise:
            last = torch.cat([last, noise_channels(hist)], 1)
        if self.kinematic:  # the prior's velocity rides along as the last two channels
            last = torch.cat([last, kinematic_velocity(hist) / VEL_SCALE], 1)
        return last


class LSTMEncoder(nn.Module):
    """CS-LSTM's encoder: linear embedding 2->32, LeakyReLU, LSTM 64, last hidden state."""

    def __init__(self, emb: int = 32, hidden: int = 64):
        super().__init__()
        self.ip = nn.Linear(2, emb)
        self.lstm = nn.LSTM(emb, hidden, batch_first=True)
        self.out_dim = hidden

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        _, (h, _) = self.lstm(F.leaky_relu(self.ip(hist / POS_SCALE), 0.1))
        return h[-1]


class VIAC(nn.Module):
    """Interaction module from the paper's text: neighbour grid -> 2 convs -> max-pool; ego dense."""

    def __init__(self, enc: int, ego_dense: int, soc: tuple[int, int]):
        super().__init__()
        self.conv1 = nn.Conv2d(enc, soc[0], 3)
        self.conv2 = nn.Conv2d(soc[0], soc[1], (3, 1))
        self.pool = nn.MaxPool2d((2, 1), padding=(1, 0))
        self.ego = nn.Linear(enc, ego_dense)
        self.out_dim = ego_dense + soc[1] * 5

    def forward(self, ego: torch.Tensor, grid: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, S, C = grid.shape
        g = grid.view(B, IFACE.grid_lanes, IFACE.grid_cells, C).permute(0, 3, 2, 1)  # [B, C, 13, 3]
        g = F.leaky_relu(self.conv1(g), 0.1)
        g = F.leaky_relu(self.conv2(g), 0.1)
        g = self.pool(g).flatten(1)
        return torch.cat([F.leaky_relu(self.ego(ego), 0.1), g], 1)


class SlotAttention(nn.Module):
    """Interaction as in the paper's public code: attention of the ego over itself and the 39 slots."""

    def __init__(self, enc: int, ego_dense: int):
        super().__init__()
        self.q = nn.Linear(enc, enc)
        self.k = nn.Linear(enc, enc)
        self.v = nn.Linear(enc, enc)
        self.ego = nn.Linear(enc, ego_dense)
        self.out_dim = ego_dense + enc

    def forward(self, ego: torch.Tensor, grid: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        keys = torch.cat([ego.unsqueeze(1), grid], 1)  # [B, 40, C]
        valid = torch.cat([torch.ones_like(mask[:, :1]), mask], 1)
        s = (self.k(keys) @ self.q(ego).unsqueeze(2)).squeeze(2) / keys.shape[-1] ** 0.5
        s = s - (1.0 - valid) * 1e4
        a = torch.softmax(s, 1).unsqueeze(2)
        ctx = (a * self.v(keys)).sum(1)
        return torch.cat([F.leaky_relu(self.ego(ego), 0.1), ctx], 1)


class Decoder(nn.Module):
    """LSTM over 25 steps fed the same context, then a linear layer to the Gaussian parameters."""

    def __init__(self, din: int, hidden: int):
        super().__init__()
        self.lstm = nn.LSTM(din, hidden, batch_first=True)
        self.op = nn.Linear(hidden, 5)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        # torch.stack rather than expand/repeat: tract's optimiser trips on the latter (DEVELOPERS.md)
        seq = torch.stack([z] * IFACE.fut_len, 1)
        h0 = torch.zeros(1, z.shape[0], self.lstm.hidden_size, dtype=z.dtype, device=z.device)
        out, _ = self.lstm(seq, (h0, h0 * 0.0))  # distinct h0/c0 values: tract LSTM pitfall
        return output_activation(self.op(out))


def output_activation(o: torch.Tensor) -> torch.Tensor:
    """[.., 5] raw -> (mu_x, mu_y) metres, (sigma_x, sigma_y) metres > 0, rho in (-1, 1)."""
    mu = o[..., 0:2] * POS_SCALE
    sig = torch.exp(o[..., 2:4].clamp(-8.0, 6.0)) * POS_SCALE
    rho = torch.tanh(o[..., 4:5]) * 0.999
    return torch.cat([mu, sig, rho], -1)


class OffsetEmbedding(nn.Module):
    """Scene-level variant: a neighbour's position relative to the ego at t0 -> a term added to its
    own-frame encoding. Zero-initialised so that a warm start from an ego-frame model begins smoothly."""

    def __init__(self, c: int):
        super().__init__()
        self.lin = nn.Linear(2, c)
        nn.init.zeros_(self.lin.weight)
        nn.init.zeros_(self.lin.bias)

    def forward(self, offset: torch.Tensor) -> torch.Tensor:
        return self.lin(offset / POS_SCALE)


def calibrated_sigma(sig: torch.Tensor, scale: torch.Tensor, floor: torch.Tensor) -> torch.Tensor:
    """[B,25,2] sigma in metres -> sqrt((scale * sigma)^2 + floor^2), both [25] per future step. The
    floor is the part of the error the network does not see in its inputs (it shrinks its sigma in dense
    SUMO-like grids that real traffic does not follow as closely), see calibrate.py."""
    s = sig * scale.view(1, -1, 1)
    return torch.sqrt(s * s + (floor * floor).view(1, -1, 1))


class TrajectoryModel(nn.Module):
    """Shared frame: ego encoder, neighbour encoder, interaction, decoder."""

    def __init__(self, ego_enc: nn.Module, nbr_enc: nn.Module, inter: nn.Module, dec_hidden: int,
                 nbr_frame: str = "ego"):  # fmt: skip
        super().__init__()
        self.ego_enc = ego_enc
        self.nbr_enc = nbr_enc
        self.inter = inter
        self.noise = bool(getattr(ego_enc, "noise", False))
        self.dec = Decoder(inter.out_dim + (2 if self.noise else 0), dec_hidden)
        if nbr_frame not in ("ego", "own"):
            raise ValueError(f"unknown nbr_frame {nbr_frame!r}")
        self.nbr_frame = nbr_frame
        self.nbr_offset = OffsetEmbedding(nbr_enc.out_dim) if nbr_frame == "own" else None
        # per-horizon calibration of sigma fitted on held-out data after training (calibrate.py):
        # sigma' = sqrt((scale * sigma)^2 + floor^2), floor in metres; ones and zeros until then
        self.register_buffer("sigma_scale", torch.ones(IFACE.fut_len))
        self.register_buffer("sigma_floor", torch.zeros(IFACE.fut_len))
        self.kinematic = bool(getattr(ego_enc, "kinematic", False))
        if self.kinematic:  # the residual starts at zero: an untrained model is constant velocity
            nn.init.zeros_(self.dec.op.weight[:2])
            nn.init.zeros_(self.dec.op.bias[:2])

    def head(self, e: torch.Tensor, grid: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Interaction + decoder; with the kinematic prior, mu = v * t + residual. With the noise input,
        the ego encoding's two noise channels (before the velocity's two) go to the decoder alone."""
        if self.noise:
            c = self.nbr_enc.out_dim - (2 if self.kinematic else 0)  # where the noise channels start
            e_in = torch.cat([e[:, :c], e[:, c + 2:]], 1)
            pred = self.dec(torch.cat([self.inter(e_in, grid, mask), e[:, c:c + 2]], 1))
        else:
            pred = self.dec(self.inter(e, grid, mask))
        mu, sig = pred[..., :2], calibrated_sigma(pred[..., 2:4], self.sigma_scale, self.sigma_floor)
        if self.kinematic:
            mu = mu + e[:, -2:].unsqueeze(1) * VEL_SCALE * horizon_times(e.dtype).view(1, -1, 1)
        return torch.cat([mu, sig, pred[..., 4:]], -1)

    def encode_nbr(self, nbr: torch.Tensor) -> torch.Tensor:
        """[N,16,2] neighbour histories relative to the ego at t0 -> [N,C] grid entries."""
        if self.nbr_offset is None:
            return self.nbr_enc(nbr)
        off = nbr[:, -1, :]
        return self.nbr_enc(nbr - off.unsqueeze(1)) + self.nbr_offset(off)

    def forward_sparse(self, ego: torch.Tensor, nbr: torch.Tensor, nbr_index: torch.Tensor) -> torch.Tensor:
        B = ego.shape[0]
        e = self.ego_enc(ego)
        C = self.nbr_enc.out_dim
        grid = torch.zeros(B * IFACE.n_slots, C, dtype=e.dtype)
        mask = torch.zeros(B * IFACE.n_slots, dtype=e.dtype)
        if nbr.shape[0]:
            grid = grid.index_copy(0, nbr_index, self.encode_nbr(nbr))
            mask = mask.index_fill(0, nbr_index, 1.0)
        return self.head(e, grid.view(B, IFACE.n_slots, C), mask.view(B, IFACE.n_slots))

    def forward(self, ego: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Dense form: ego [B,16,2], nbr [B,39,16,2], mask [B,39] -> [B,25,5]."""
        B = ego.shape[0]
        e = self.ego_enc(ego)
        n = self.encode_nbr(nbr.reshape(B * IFACE.n_slots, IFACE.hist_len, 2))
        grid = n.view(B, IFACE.n_slots, -1) * mask.unsqueeze(2)
        return self.head(e, grid, mask)


@dataclass
class CSLSTMConfig:
    emb: int = 32
    enc: int = 64
    dyn: int = 32
    soc_conv: tuple[int, int] = (16, 16)
    decoder_hidden: int = 128
    name: str = "cslstm"
    extra: dict = field(default_factory=dict)


def build_deeptrack(cfg: DeepTrackConfig) -> TrajectoryModel:
    ego, nbr = TCNEncoder(cfg, noise=cfg.noise_input), TCNEncoder(cfg)
    if cfg.interaction == "viac":
        inter = VIAC(nbr.out_dim, cfg.ego_dense, cfg.soc_conv)
    elif cfg.interaction == "attention":
        inter = SlotAttention(nbr.out_dim, cfg.ego_dense)
    else:
        raise ValueError(f"unknown interaction {cfg.interaction!r}")
    m = TrajectoryModel(ego, nbr, inter, cfg.decoder_hidden, cfg.nbr_frame)
    m.config = asdict(cfg)
    return m


def build_cslstm(cfg: CSLSTMConfig) -> TrajectoryModel:
    """CS-LSTM without manoeuvre classes: one shared LSTM encoder for ego and neighbours."""
    enc = LSTMEncoder(cfg.emb, cfg.enc)
    inter = VIAC(cfg.enc, cfg.dyn, cfg.soc_conv)
    m = TrajectoryModel(enc, enc, inter, cfg.decoder_hidden)
    m.config = asdict(cfg)
    return m


def build(kind: str, **kw) -> TrajectoryModel:
    if kind == "cslstm":
        return build_cslstm(CSLSTMConfig(**kw))
    if kind in VARIANTS:
        return build_deeptrack(VARIANTS[kind])
    return build_deeptrack(DeepTrackConfig(**kw))


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def count_macs(m: TrajectoryModel) -> int:
    """Multiply-accumulates of one dense forward (batch 1, all 39 slots encoded) via forward hooks."""
    total = [0]

    def conv(mod, inp, out):
        k = mod.weight.shape[1] * mod.weight[0, 0].numel()
        total[0] += out.numel() * k

    def lin(mod, inp, out):
        total[0] += out.numel() * mod.in_features

    def lstm(mod, inp, out):
        x = inp[0]
        T, B = x.shape[1], x.shape[0]
        H = mod.hidden_size
        total[0] += B * T * 4 * H * (mod.input_size + H)

    hooks = []
    for mod in m.modules():
        if isinstance(mod, (nn.Conv1d, nn.Conv2d)):
            hooks.append(mod.register_forward_hook(conv))
        elif isinstance(mod, nn.Linear):
            hooks.append(mod.register_forward_hook(lin))
        elif isinstance(mod, nn.LSTM):
            hooks.append(mod.register_forward_hook(lstm))
    m.eval()
    with torch.no_grad():
        m(torch.zeros(1, IFACE.hist_len, 2), torch.zeros(1, IFACE.n_slots, IFACE.hist_len, 2),
          torch.ones(1, IFACE.n_slots))  # fmt: skip
    for h in hooks:
        h.remove()
    return total[0]


def nll_loss(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """Bivariate Gaussian negative log-likelihood per point (nats), mean over batch and steps."""
    mux, muy, sx, sy, rho = pred.unbind(-1)
    dx, dy = fut[..., 0] - mux, fut[..., 1] - muy
    z = (dx / sx) ** 2 + (dy / sy) ** 2 - 2 * rho * dx * dy / (sx * sy)
    omr = 1 - rho**2
    nll = z / (2 * omr) + torch.log(sx * sy) + 0.5 * torch.log(omr) + torch.log(torch.tensor(2 * torch.pi))
    return nll.mean()


def mse_loss(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    return ((pred[..., :2] - fut) ** 2).sum(-1).mean()
