#!/usr/bin/env python3
"""An eager PyTorch replica of fact's pi0.5-style policy, to measure fact against PyTorch.

The model is built from the config that `fact model info --json` prints, module for module:
the CNN image encoder and its grid tokens, the hashed-text and state embeddings, the joint
transformer (per layer the prefix with the backbone's weights and the suffix with the action
expert's, one attention under pi0's block mask), the expert's adaptive RMSNorm time
conditioning, the action head, and the force methods FACT (delta-gamma on every AdaRMS scale,
a shared causal TCN over 30 history windows plus the current one, their tokens attended by
the action tokens through a separate gated softmax, a 0.5 N contact gate on the gradients),
TA-VLA (one history token) and ForceVLA (a LIMoE block on the final prefix output).

Before it times anything it checks itself against fact: parameters per module (fact's
module names) and the multiply-adds of one sampling call, counted by PyTorch's
`FlopCounterMode` over the same parts fact counts (`fact model info --json`'s
`sampling_macs`). A mismatch stops the run.

What it times, as `fact bench policy` does:
- sampling: one action chunk (10 Euler steps) from one observation on one thread, the
  prefix and the context tokens run once and their keys and values cached, the time
  modulation of the steps computed once per model; for FACT also the rollout call, in which
  only the newest F/T window goes through the TCN (the others come from a window cache);
- training: samples per second of full training steps (flow-matching loss, backward, gradient
  clipping at 1, AdamW) at batch 32 on two threads.

The TCN computes, as fact's does, only the steps its last output depends on (training and
sampling; `--tcn full` runs it over the whole window in training), so both do the same
arithmetic.

Usage (see bench/README.md):
    python bench/pytorch/replica.py --fact target/release/fact --methods none,fact,tavla,forcevla
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import subprocess
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

# fact_core: 400 Hz F/T in windows of 27 samples (one per 15 Hz policy step), 30 of them.
WINDOW_LEN = 27
WRENCH_DIM = 6
HISTORY_LEN = 30
EPS = 1e-6


def run_json(cmd: list[str], who: str = "replica"):
    """The JSON a command prints; a missing binary or a failed command ends the run, naming it."""
    try:
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    except FileNotFoundError:
        sys.exit(f"{who}: {cmd[0]!r} not found (build fact with `cargo build --release`)")
    except subprocess.CalledProcessError as e:
        sys.exit(f"{who}: `{' '.join(cmd)}` failed:\n{e.stderr.strip()}")
    return json.loads(out)


def fact_info(binary: str, preset: str, method: str, layers: int | None) -> dict:
    """`fact model info --json` for one preset and force method."""
    cmd = [binary, "model", "info", "--preset", preset, "--force", method, "--json"]
    if layers is not None:
        cmd += ["--layers", str(layers)]
    return run_json(cmd)


# ----------------------------------------------------------------------------- building blocks


def rms(x: torch.Tensor) -> torch.Tensor:
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + EPS)


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")


def contact_gate(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Forward value `x`; the gradient reaching `x` multiplied by `mask` (per sample)."""
    frozen = x.detach()
    shape = (x.shape[0],) + (1,) * (x.dim() - 1)
    return frozen + (x - frozen) * mask.view(shape)


class RmsNorm(nn.Module):
    """Gemma's RMSNorm, scale 1 + weight (the weight starts at 0)."""

    def __init__(self, d: int):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(d))

    def mod(self, dg=None):
        scale = 1.0 + self.weight
        scale = scale.view(1, 1, -1) if dg is None else scale.view(1, 1, -1) + dg.unsqueeze(1)
        return scale, None, None


class AdaRms(nn.Module):
    """pi0.5's adaptive RMSNorm: the time condition gives scale, shift and a residual gate
    (zero-initialised); FACT's delta-gamma is added to the scale."""

    def __init__(self, d: int):
        super().__init__()
        self.modulation = nn.Linear(d, 3 * d)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def raw(self, cond):
        """Scale, shift and gate before delta-gamma: from `cond` `(b, d)`, or the bias alone
        (the context tokens, which take no time condition)."""
        m = self.modulation.bias.view(1, 1, -1) if cond is None else self.modulation(cond).unsqueeze(1)
        return m.chunk(3, dim=-1)

    def mod(self, cond=None, dg=None, raw=None):
        scale, shift, gate = self.raw(cond) if raw is None else raw
        if dg is not None:
            scale = scale + dg.unsqueeze(1)
        return 1.0 + scale, shift, gate


def apply_mod(x, m):
    scale, shift, gate = m
    y = rms(x) * scale
    if shift is not None:
        y = y + shift
    return y, gate


def residual(x, y, gate):
    return x + y if gate is None else x + y * gate


class Attn(nn.Module):
    def __init__(self, d: int, heads: int, kv_heads: int, hd: int):
        super().__init__()
        self.q = nn.Linear(d, heads * hd, bias=False)
        self.k = nn.Linear(d, kv_heads * hd, bias=False)
        self.v = nn.Linear(d, kv_heads * hd, bias=False)
        self.o = nn.Linear(heads * hd, d, bias=False)


class Mlp(nn.Module):
    """Gemma's gated MLP."""

    def __init__(self, d: int, hidden: int):
        super().__init__()
        self.gate = nn.Linear(d, hidden, bias=False)
        self.up = nn.Linear(d, hidden, bias=False)
        self.down = nn.Linear(hidden, d, bias=False)

    def forward(self, x):
        return self.down(gelu_tanh(self.gate(x)) * self.up(x))


class Layer(nn.Module):
    """One stream's weights in one joint layer."""

    def __init__(self, d, mlp, heads, kv_heads, hd, ada: bool):
        super().__init__()
        self.pre_norm = AdaRms(d) if ada else RmsNorm(d)
        self.attn = Attn(d, heads, kv_heads, hd)
        self.post_norm = AdaRms(d) if ada else RmsNorm(d)
        self.mlp = Mlp(d, mlp)


def sincos(tau: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    frac = torch.arange(half, dtype=torch.float64) / max(half - 1, 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    arg = tau.double().unsqueeze(1) / period.unsqueeze(0) * 2.0 * math.pi
    return torch.cat([arg.sin(), arg.cos()], dim=1).float()


# ----------------------------------------------------------------------------- force encoders


class CausalTcn(nn.Module):
    """Dilated causal TCN (blocks of two convolutions, ReLU, a 1 x 1 skip where the width
    changes); `last` computes only the steps the last output reads, as fact's
    `CausalTcn::forward_last`."""

    def __init__(self, c_in, hidden, blocks, kernel, t):
        super().__init__()
        self.kernel = kernel
        # Whether `last` runs the whole-window convolutions (see `--tcn`).
        self.full = False
        self.convs1 = nn.ModuleList()
        self.convs2 = nn.ModuleList()
        self.skips = nn.ModuleList()
        for i in range(blocks):
            cin = c_in if i == 0 else hidden
            self.convs1.append(nn.Linear(kernel * cin, hidden))
            self.convs2.append(nn.Linear(kernel * hidden, hidden))
            self.skips.append(nn.Linear(cin, hidden, bias=False) if cin != hidden else nn.Identity())
        self.plans = self._plans(blocks, t)

    def _plans(self, blocks, t):
        def reads(out, d):
            return sorted({p - j * d for p in out for j in range(self.kernel) if p - j * d >= 0})

        plans, out = [], [t - 1]
        for i in reversed(range(blocks)):
            d = 1 << i
            mid = reads(out, d)
            inp = sorted(set(reads(mid, d)) | set(out))
            pad = len(inp)  # the zero row

            def idx(have, want, dd=d, n=pad):
                pos = {p: r for r, p in enumerate(have)}
                return [
                    [pos[p - (self.kernel - 1 - j) * dd] if p - (self.kernel - 1 - j) * dd >= 0 else n for j in range(self.kernel)]
                    for p in want
                ]

            plans.append(
                dict(
                    mid_taps=torch.tensor(idx(inp, mid)),
                    out_taps=torch.tensor(idx(mid, out, n=len(mid))),
                    skip=torch.tensor([inp.index(p) for p in out]),
                )
            )
            out = inp
        plans.reverse()
        self.first_input = torch.tensor(out)
        return plans

    @staticmethod
    def _conv(x, taps, lin):
        # x: (n, positions, c); one zero row appended for the padding.
        z = torch.cat([x, x.new_zeros(x.shape[0], 1, x.shape[2])], dim=1)
        g = z[:, taps.reshape(-1), :].reshape(x.shape[0], taps.shape[0], -1)
        return lin(g)

    def last(self, x):
        """`(n, t, c_in)` -> `(n, hidden)`."""
        return self.last_full(x) if self.full else self.last_pruned(x)

    def last_full(self, x):
        """The same output from convolutions over every step (`F.conv1d`, causal padding):
        3.2x the multiply-adds of the pruned plan at FACT's sizes, in fewer, larger kernels
        (`--tcn full`)."""
        k = self.kernel
        x = x.transpose(1, 2)
        for i, (c1, c2, skip) in enumerate(zip(self.convs1, self.convs2, self.skips)):
            d = 1 << i

            def conv(z, lin):
                w = lin.weight.view(lin.weight.shape[0], k, -1).permute(0, 2, 1)
                return F.conv1d(F.pad(z, ((k - 1) * d, 0)), w, lin.bias, dilation=d)

            h = F.relu(conv(F.relu(conv(x, c1)), c2))
            sk = x if isinstance(skip, nn.Identity) else F.conv1d(x, skip.weight.unsqueeze(-1))
            x = F.relu(h + sk)
        return x[:, :, -1]

    def last_pruned(self, x):
        h = x[:, self.first_input, :]
        for plan, c1, c2, skip in zip(self.plans, self.convs1, self.convs2, self.skips):
            mid = F.relu(self._conv(h, plan["mid_taps"], c1))
            out = F.relu(self._conv(mid, plan["out_taps"], c2))
            h = F.relu(out + skip(h[:, plan["skip"], :]))
        return h[:, -1, :]


class Fact(nn.Module):
    def __init__(self, f: dict, de: int, layers: int, hq: int):
        super().__init__()
        h = f["mlp_hidden"] or de
        self.state1 = nn.Linear(WRENCH_DIM, h)
        self.state2 = nn.Linear(h, h)
        self.w_gamma = nn.Linear(h, de)
        nn.init.zeros_(self.w_gamma.weight)
        nn.init.zeros_(self.w_gamma.bias)
        self.tcn = CausalTcn(WRENCH_DIM, f["tcn_hidden"], f["tcn_blocks"], f["tcn_kernel"], WINDOW_LEN)
        self.token = nn.Linear(f["tcn_hidden"], de)
        self.attn_gates = nn.Parameter(torch.zeros(layers, hq))
        self.threshold = f["contact_threshold"]

    def parts(self):
        tcn = sum(p.numel() for p in self.tcn.parameters()) + sum(p.numel() for p in self.token.parameters())
        cur = sum(p.numel() for m in (self.state1, self.state2, self.w_gamma) for p in m.parameters())
        return {"force.fact.current": cur, "force.fact.history": tcn + self.attn_gates.numel()}

    def window_tokens(self, windows):
        return self.token(self.tcn.last(windows))

    def encode(self, current, history, tokens=None):
        """current `(b, 27, 6)`, history `(b, 30, 27, 6)`; `tokens` the history's tokens from a
        window cache `(b, 30, de)` (then only the current window runs the TCN)."""
        b = current.shape[0]
        mask = (current[:, :, 2].mean(1) > self.threshold).float()
        dg = contact_gate(self.w_gamma(F.silu(self.state2(F.silu(self.state1(current.mean(1)))))), mask)
        if tokens is None:
            tokens = self.window_tokens(history.reshape(b * HISTORY_LEN, WINDOW_LEN, WRENCH_DIM)).view(b, HISTORY_LEN, -1)
        cur = self.window_tokens(current).unsqueeze(1)
        extra = contact_gate(torch.cat([tokens, cur], 1), mask)
        gates = contact_gate(self.attn_gates.unsqueeze(0).expand(b, -1, -1), mask)
        return dict(delta_gamma=dg, extra=extra, gates=gates)


class TaVla(nn.Module):
    def __init__(self, t: dict, de: int, layers: int, hq: int):
        super().__init__()
        self.frames = t["frames"]
        self.l1 = nn.Linear(self.frames * WRENCH_DIM, 2 * de)
        self.l2 = nn.Linear(2 * de, de)
        self.attn_gates = nn.Parameter(torch.zeros(layers, hq))

    def parts(self):
        return {"force.tavla": sum(p.numel() for p in self.parameters())}

    def encode(self, current, history, tokens=None):
        b = current.shape[0]
        means = history.mean(2)
        stride = max(HISTORY_LEN // self.frames, 1)
        idx = [HISTORY_LEN - 1 - (self.frames - 1 - k) * stride for k in range(self.frames)]
        tok = self.l2(F.silu(self.l1(means[:, idx, :].reshape(b, -1)))).unsqueeze(1)
        return dict(delta_gamma=None, extra=tok, gates=self.attn_gates.unsqueeze(0).expand(b, -1, -1))


class ForceVla(nn.Module):
    def __init__(self, f: dict, db: int, de: int, heads: int, hd: int, horizon: int):
        super().__init__()
        hidden = f["expert_hidden"] or max(db // 2, 1)
        self.heads, self.hd, self.horizon = heads, hd, horizon
        self.token = nn.Linear(WRENCH_DIM, db)
        self.norm1 = RmsNorm(db)
        self.qkv = nn.Linear(db, 3 * heads * hd, bias=False)
        self.out = nn.Linear(heads * hd, db, bias=False)
        self.norm2 = RmsNorm(db)
        self.router = nn.Linear(db, f["experts"], bias=False)
        self.experts = nn.ModuleList(Mlp(db, hidden) for _ in range(f["experts"]))
        self.to_expert = nn.Linear(db, de)
        nn.init.zeros_(self.to_expert.weight)
        nn.init.zeros_(self.to_expert.bias)

    def parts(self):
        tok = sum(p.numel() for p in self.token.parameters())
        return {"force.forcevla.token": tok, "force.forcevla.limoe": sum(p.numel() for p in self.parameters()) - tok}

    def encode(self, current, history, tokens=None):
        return dict(delta_gamma=None, extra=None, gates=None, current=current)

    def offset(self, prefix, current):
        b, lp, d = prefix.shape
        x = torch.cat([prefix, self.token(current.mean(1)).unsqueeze(1)], 1)
        y = self.qkv(apply_mod(x, self.norm1.mod())[0])
        q, k, v = (t.view(b, lp + 1, self.heads, self.hd).transpose(1, 2) for t in y.chunk(3, -1))
        x = x + self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, lp + 1, -1))
        h = apply_mod(x, self.norm2.mod())[0]
        probs = torch.softmax(self.router(h), -1)
        weights = probs * F.one_hot(probs.detach().argmax(-1), probs.shape[-1]).to(probs.dtype)
        # Every expert runs on every token; the top-1 choice is a mask (as fact's).
        moe = sum(e(h) * weights[..., i : i + 1] for i, e in enumerate(self.experts))
        return self.to_expert(x + moe)[:, -self.horizon :, :]


# ----------------------------------------------------------------------------- the policy


class Policy(nn.Module):
    def __init__(self, info: dict):
        super().__init__()
        c = info["config"]
        self.c = c
        if c["variant"] != "pi05":
            sys.exit(f"replica: variant {c['variant']!r}: only pi05 is replicated")
        v = c["vision"]
        if v.get("encoder", "grid") != "grid" or v.get("coords", False):
            sys.exit("replica: only the grid image encoder without coordinate channels is replicated")
        a = c["attention"]
        self.heads, self.kv_heads, self.hd, self.n_layers = a["heads"], a["kv_heads"], a["head_dim"], a["layers"]
        db, de = c["backbone"]["width"], c["expert"]["width"]
        self.db, self.de = db, de
        self.horizon, self.action_dim = c["horizon"], c["action_dim"]
        self.cameras, self.grid = v["cameras"], v["grid"]
        self.image_tokens = self.cameras * self.grid * self.grid
        self.text_len = c["language"]["max_tokens"]
        self.prefix_len = self.image_tokens + self.text_len + 1
        # backbone
        convs, cin = [], 3
        for ch in v["cnn_channels"]:
            convs.append(nn.Conv2d(cin, ch, 3, stride=2, padding=1))
            cin = ch
        self.cnn = nn.ModuleList(convs)
        self.image_proj = nn.Linear(cin, db)
        self.camera_emb = nn.Parameter(torch.randn(self.cameras, db) * 0.02)
        self.image_pos = nn.Parameter(torch.randn(self.grid * self.grid, db) * 0.02)
        self.text_emb = nn.Parameter(torch.randn(c["language"]["vocab_size"], db) * 0.02)
        self.text_pos = nn.Parameter(torch.randn(self.text_len, db) * 0.02)
        self.state_proj = nn.Linear(c["state_dim"], db)
        mk = lambda d, m, ada: Layer(d, m, self.heads, self.kv_heads, self.hd, ada)  # noqa: E731
        self.blayers = nn.ModuleList(mk(db, c["backbone"]["mlp"], False) for _ in range(self.n_layers))
        # expert
        self.action_in = nn.Linear(self.action_dim, de)
        self.action_pos = nn.Parameter(torch.randn(self.horizon, de) * 0.02)
        self.time1 = nn.Linear(de, de)
        self.time2 = nn.Linear(de, de)
        self.elayers = nn.ModuleList(mk(de, c["expert"]["mlp"], True) for _ in range(self.n_layers))
        self.final_norm = AdaRms(de)
        self.action_out = nn.Linear(de, self.action_dim)
        # force
        method = c["force"]["method"]
        self.method = method if isinstance(method, str) else next(iter(method))
        spec = {} if isinstance(method, str) else method[self.method]
        hq = self.heads * self.hd
        # The config's names (serde's) of the methods.
        builders = {
            "none": lambda: None,
            "fact": lambda: Fact(spec, de, self.n_layers, hq),
            "ta_vla": lambda: TaVla(spec, de, self.n_layers, hq),
            "force_vla": lambda: ForceVla(spec, db, de, self.heads, self.hd, self.horizon),
        }
        if self.method not in builders:
            sys.exit(f"replica: force method {self.method!r} is not replicated (only {', '.join(builders)})")
        if c["force"].get("noise"):
            sys.exit("replica: force-to-noise is not replicated")
        self.force = builders[self.method]()

    # -- parameter counts under fact's module names
    def parts(self) -> dict:
        n = lambda *ms: sum(p.numel() for m in ms for p in (m.parameters() if isinstance(m, nn.Module) else [m]))  # noqa: E731
        out = {
            "backbone.vision": n(self.cnn, self.image_proj, self.camera_emb, self.image_pos),
            "backbone.text": n(self.text_emb, self.text_pos),
            "backbone.state": n(self.state_proj),
            "backbone.layers": n(self.blayers),
            "expert.embed": n(self.action_in, self.action_pos, self.time1, self.time2),
            "expert.layers": n(self.elayers),
            "expert.head": n(self.final_norm, self.action_out),
        }
        if self.force is not None:
            out.update(self.force.parts())
        return out

    # -- the prefix
    def embed_prefix(self, images, text, state):
        """images `(b * cameras, 3, s, s)`, text `(b, t)` ids, state `(b, state_dim)`."""
        x = images
        for conv in self.cnn:
            x = F.relu(conv(x))
        x = F.adaptive_avg_pool2d(x, self.grid)
        n, ch = x.shape[:2]
        b = n // self.cameras
        tok = self.image_proj(x.view(n, ch, -1).transpose(1, 2)).view(b, self.cameras, -1, self.db)
        tok = (tok + self.camera_emb.view(1, self.cameras, 1, -1) + self.image_pos.view(1, 1, -1, self.db)).reshape(b, -1, self.db)
        txt = self.text_emb[text] + self.text_pos.unsqueeze(0)
        return torch.cat([tok, txt, self.state_proj(state).unsqueeze(1)], 1)

    def time_cond(self, tau):
        return F.silu(self.time2(F.silu(self.time1(sincos(tau, self.de)))))

    def heads_of(self, x, n):
        b, l, _ = x.shape
        x = x.view(b, l, n, self.hd).transpose(1, 2)
        if n != self.heads:
            x = x.repeat_interleave(self.heads // n, dim=1)
        return x

    def qkv(self, layer, x, m):
        h, gate = apply_mod(x, m)
        a = layer.attn
        return self.heads_of(a.q(h), self.heads), self.heads_of(a.k(h), self.kv_heads), self.heads_of(a.v(h), self.kv_heads), gate

    def kv_only(self, layer, x, m):
        h, _ = apply_mod(x, m)
        return self.heads_of(layer.attn.k(h), self.kv_heads), self.heads_of(layer.attn.v(h), self.kv_heads)

    def finish(self, layer, x, att, gate_a, post):
        b, _, l, _ = att.shape
        x = residual(x, layer.attn.o(att.transpose(1, 2).reshape(b, l, -1)), gate_a)
        h, gate_m = apply_mod(x, post)
        return residual(x, layer.mlp(h), gate_m)

    def suffix_mods(self, norm, n_ctx, cond, dg, raw=None):
        """A suffix norm's modulation for its context rows (bias only) and action rows."""
        return norm.mod(None, dg), norm.mod(cond, dg, raw)

    def apply_rows(self, x, n_ctx, mods):
        if n_ctx == 0:
            return apply_mod(x, mods[1])
        yc, gc = apply_mod(x[:, :n_ctx], mods[0])
        ya, ga = apply_mod(x[:, n_ctx:], mods[1])
        b, l, d = x.shape
        return torch.cat([yc, ya], 1), torch.cat([gc.expand(b, n_ctx, d), ga.expand(b, l - n_ctx, d)], 1)

    def gated_extra_attention(self, qa, k, v, gates, l):
        """Action queries over the extras through their own softmax, values gated per feature."""
        b = qa.shape[0]
        v = v * gates[:, l].view(b, self.heads, 1, self.hd)
        return F.scaled_dot_product_attention(qa, k, v)

    # -- training: one joint pass, nothing cached
    def forward(self, images, text, text_valid, state, noisy, tau, current=None, history=None):
        b = state.shape[0]
        force = self.force.encode(current, history) if self.force is not None else {}
        extra, dg, gates = force.get("extra"), force.get("delta_gamma"), force.get("gates")
        n_x = 0 if extra is None else extra.shape[1]
        p = self.embed_prefix(images, text, state)
        cond = self.time_cond(tau)
        a = self.action_in(noisy) + self.action_pos.unsqueeze(0)
        s = a if extra is None else torch.cat([extra, a], 1)
        lp, ls, h = self.prefix_len, s.shape[1], self.horizon
        # pi0's block mask: prefix sees the (real) prefix; extras see prefix and extras; actions
        # see prefix and actions (the extras through the gated softmax).
        L = lp + ls
        allowed = torch.zeros(b, 1, L, L, dtype=torch.bool)
        key_ok = torch.ones(b, L, dtype=torch.bool)
        key_ok[:, self.image_tokens : self.image_tokens + self.text_len] = text_valid
        allowed[:, :, :, :lp] = key_ok[:, None, None, :lp]
        allowed[:, :, lp : lp + n_x, lp : lp + n_x] = True
        allowed[:, :, lp + n_x :, lp + n_x :] = True
        last_full = self.n_layers if self.method == "force_vla" else self.n_layers - 1
        for l, (bl, el) in enumerate(zip(self.blayers, self.elayers)):
            pre = self.suffix_mods(el.pre_norm, n_x, cond, dg)
            post = self.suffix_mods(el.post_norm, n_x, cond, dg)
            qp, kp, vp, _ = self.qkv(bl, p, bl.pre_norm.mod())
            hs, gs = self.apply_rows(s, n_x, pre)
            qs, ks, vs = self.heads_of(el.attn.q(hs), self.heads), self.heads_of(el.attn.k(hs), self.kv_heads), self.heads_of(el.attn.v(hs), self.kv_heads)
            att = F.scaled_dot_product_attention(torch.cat([qp, qs], 2), torch.cat([kp, ks], 2), torch.cat([vp, vs], 2), attn_mask=allowed)
            if n_x > 0:
                ax = self.gated_extra_attention(qs[:, :, n_x:], ks[:, :, :n_x], vs[:, :, :n_x], gates, l)
                att = torch.cat([att[:, :, : L - h], att[:, :, L - h :] + ax], 2)
            # suffix: residual gates per row
            b_, _, _, _ = att.shape
            sa = att[:, :, lp:]
            x = residual(s, el.attn.o(sa.transpose(1, 2).reshape(b_, ls, -1)), gs)
            hm, gm = self.apply_rows(x, n_x, post)
            s = residual(x, el.mlp(hm), gm)
            if l < last_full:
                p = self.finish(bl, p, att[:, :, :lp], None, bl.post_norm.mod())
        y, _ = apply_mod(s[:, -h:], self.final_norm.mod(cond, dg))
        if self.method == "force_vla":
            y = y + self.force.offset(p, current)
        return self.action_out(y)

    # -- sampling: prefix and context once, cached; then the Euler steps
    @torch.no_grad()
    def step_mods(self, steps):
        """Per Euler step and layer, the AdaRMS modulations of the action rows before
        delta-gamma (computed once per model, as fact's sampler does)."""
        taus = torch.tensor([1.0 - i / steps for i in range(steps)])
        cond = self.time_cond(taus)
        out = []
        for i in range(steps):
            ci = cond[i : i + 1]
            out.append(
                dict(
                    layers=[(el.pre_norm.raw(ci), el.post_norm.raw(ci)) for el in self.elayers],
                    final=self.final_norm.raw(ci),
                )
            )
        return out

    def cache(self, p, text_valid, force):
        """The cache pass: the prefix through the backbone (its last layer only to keys and
        values) and the context tokens through the expert."""
        b = p.shape[0]
        lp = self.prefix_len
        extra, dg = force.get("extra"), force.get("delta_gamma")
        n_x = 0 if extra is None else extra.shape[1]
        key_ok = torch.ones(b, lp, dtype=torch.bool)
        key_ok[:, self.image_tokens : self.image_tokens + self.text_len] = text_valid
        pmask = key_ok[:, None, None, :].expand(b, 1, lp, lp)
        layers, s = [], extra
        last_full = self.n_layers if self.method == "force_vla" else self.n_layers - 1
        for l, (bl, el) in enumerate(zip(self.blayers, self.elayers)):
            if l < last_full:
                qp, kp, vp, _ = self.qkv(bl, p, bl.pre_norm.mod())
                att = F.scaled_dot_product_attention(qp, kp, vp, attn_mask=pmask)
            else:
                kp, vp = self.kv_only(bl, p, bl.pre_norm.mod())
            xk = xv = None
            if s is not None:
                qs, ks, vs, gs = self.qkv(el, s, el.pre_norm.mod(None, dg))
                mask = torch.cat([key_ok[:, None, None, :].expand(b, 1, n_x, lp), torch.ones(b, 1, n_x, n_x, dtype=torch.bool)], 3)
                sa = F.scaled_dot_product_attention(qs, torch.cat([kp, ks], 2), torch.cat([vp, vs], 2), attn_mask=mask)
                xk, xv = ks, vs * force["gates"][:, l].view(b, self.heads, 1, self.hd)
                s = self.finish(el, s, sa, gs, el.post_norm.mod(None, dg))
            layers.append((kp, vp, xk, xv))
            if l < last_full:
                p = self.finish(bl, p, att, None, bl.post_norm.mod())
        return layers, key_ok, p

    @torch.no_grad()
    def sample(self, obs, noise, mods, tokens=None):
        b = noise.shape[0]
        force = self.force.encode(obs["current"], obs["history"], tokens) if self.force is not None else {}
        p = self.embed_prefix(obs["images"], obs["text"], obs["state"])
        return self.sample_from(p, obs, force, noise, mods)

    def sample_from(self, p, obs, force, noise, mods):
        b, h = noise.shape[0], self.horizon
        dg = force.get("delta_gamma")
        layers, key_ok, p_out = self.cache(p, obs["text_valid"], force)
        offset = self.force.offset(p_out, obs["current"]) if self.method == "force_vla" else None
        mask = torch.cat([key_ok[:, None, None, :].expand(b, 1, h, self.prefix_len), torch.ones(b, 1, h, h, dtype=torch.bool)], 3)
        x, dt = noise, -1.0 / len(mods)
        for m in mods:
            s = self.action_in(x) + self.action_pos.unsqueeze(0)
            for l, el in enumerate(self.elayers):
                kp, vp, xk, xv = layers[l]
                pre = el.pre_norm.mod(None, dg, m["layers"][l][0])
                post = el.post_norm.mod(None, dg, m["layers"][l][1])
                q, k, v, ga = self.qkv(el, s, pre)
                att = F.scaled_dot_product_attention(q, torch.cat([kp, k], 2), torch.cat([vp, v], 2), attn_mask=mask)
                if xk is not None:
                    att = att + F.scaled_dot_product_attention(q, xk, xv)
                s = self.finish(el, s, att, ga, post)
            y, _ = apply_mod(s, self.final_norm.mod(None, dg, m["final"]))
            if offset is not None:
                y = y + offset
            x = x + dt * self.action_out(y)
        return x


# ----------------------------------------------------------------------------- data and checks


def synthetic(c: dict, b: int, g: torch.Generator) -> dict:
    v = c["vision"]
    s = v["image_size"]
    t = c["language"]["max_tokens"]
    text_valid = torch.ones(b, t, dtype=torch.bool)
    text_valid[:, t - 2 :] = False
    # Pushing (fz of a few N) so FACT's contact gate is open, as fact bench's synthetic samples.
    current = torch.randn(b, WINDOW_LEN, WRENCH_DIM, generator=g)
    current[:, :, 2] += 3.0
    return dict(
        images=torch.rand(b * v["cameras"], 3, s, s, generator=g) * 2 - 1,
        text=torch.randint(0, c["language"]["vocab_size"], (b, t), generator=g),
        text_valid=text_valid,
        state=torch.randn(b, c["state_dim"], generator=g),
        current=current,
        history=torch.randn(b, HISTORY_LEN, WINDOW_LEN, WRENCH_DIM, generator=g),
        actions=torch.randn(b, c["horizon"], c["action_dim"], generator=g),
    )


def count_macs(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops() // 2


def check(model: Policy, info: dict, obs: dict, mods) -> dict:
    """Parameters per module and the multiply-adds of one sampling call, against fact's."""
    problems = []
    ours = model.parts()
    for k in sorted(set(ours) | set(info["modules"])):
        if ours.get(k) != info["modules"].get(k):
            problems.append(f"parameters of {k}: replica {ours.get(k)}, fact {info['modules'].get(k)}")
    # The parts fact counts: no image encoder, text or state embedding; FACT's window cache
    # (the history's tokens cached, the current window encoded); the time modulation of the
    # steps precomputed.
    noise = torch.zeros(1, model.horizon, model.action_dim)
    with torch.no_grad():
        p = model.embed_prefix(obs["images"], obs["text"], obs["state"])
        tokens = None
        if model.method == "fact":
            b = obs["current"].shape[0]
            tokens = model.force.window_tokens(obs["history"].reshape(b * HISTORY_LEN, WINDOW_LEN, WRENCH_DIM)).view(b, HISTORY_LEN, -1)

        def call():
            f = model.force.encode(obs["current"], obs["history"], tokens) if model.force is not None else {}
            model.sample_from(p, obs, f, noise, mods)

        macs = count_macs(call)
    want = info["sampling_macs"]
    total = sum(want.values())
    if macs != total:
        problems.append(f"sampling MACs: replica {macs}, fact {total} ({want})")
    gap = self_consistent(model, info)
    if gap > 1e-3:
        problems.append(f"the cached sampler's first step is {gap:.2e} (relative) from the uncached forward")
    if problems:
        sys.exit("replica does not match fact:\n  " + "\n  ".join(problems))
    return dict(params=sum(ours.values()), sampling_macs=macs)


def self_consistent(model: Policy, info: dict) -> float:
    """The cached sampler's first Euler step against the uncached training forward at tau = 1,
    on a copy with every weight random (the zero-initialised gates would hide the expert);
    returns the largest difference relative to the largest value (absolute below 1)."""
    m = copy.deepcopy(model)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn_like(p) * 0.1)
        obs = synthetic(info["config"], 2, torch.Generator().manual_seed(1))
        obs["text_valid"][1, 3:] = False
        noise = torch.randn(2, m.horizon, m.action_dim)
        cached = m.sample(obs, noise, m.step_mods(1))
        v = m(obs["images"], obs["text"], obs["text_valid"], obs["state"], noise, torch.ones(2), obs["current"], obs["history"])
    return ((cached - (noise - v)).abs().max() / cached.abs().max().clamp(min=1.0)).item()


def percentile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))]


def bench_sampling(model: Policy, obs: dict, mods, iters: int, rollout: bool) -> float:
    noise = torch.randn(1, model.horizon, model.action_dim)
    tokens = None
    if rollout:
        with torch.no_grad():
            tokens = model.force.window_tokens(obs["history"].reshape(HISTORY_LEN, WINDOW_LEN, WRENCH_DIM)).view(1, HISTORY_LEN, -1)
    ms = []
    for i in range(iters + 5):
        t0 = time.perf_counter()
        model.sample(obs, noise, mods, tokens)
        if i >= 5:
            ms.append((time.perf_counter() - t0) * 1e3)
    return percentile(ms, 0.5)


def bench_training(model: Policy, c: dict, batch: int, steps: int, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    data = [synthetic(c, batch, g) for _ in range(4)]

    def step(d):
        tau = torch.distributions.Beta(1.5, 1.0).sample((batch,)) * 0.999 + 0.001
        eps = torch.randn_like(d["actions"])
        t3 = tau.view(-1, 1, 1)
        noisy = eps * t3 + d["actions"] * (1 - t3)
        v = model(d["images"], d["text"], d["text_valid"], d["state"], noisy, tau, d["current"], d["history"])
        loss = (v - (eps - d["actions"])).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    for i in range(2):
        step(data[i % 4])
    t0 = time.perf_counter()
    for i in range(steps):
        step(data[i % 4])
    return batch * steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fact", default="target/release/fact", help="the fact binary (for `model info --json`)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--layers", type=int, default=None)
    ap.add_argument("--methods", default="none,fact,tavla,forcevla")
    ap.add_argument("--iters", type=int, default=200, help="timed sampling calls per method")
    ap.add_argument("--train-steps", type=int, default=20, help="timed training steps (0: none)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--train-threads", type=int, default=2)
    ap.add_argument(
        "--tcn",
        choices=["full", "pruned"],
        default="pruned",
        help="FACT's TCN in training: fact's plan of the last step's receptive field (the default; also the faster in PyTorch, 145 against 120 samples/s here) or convolutions over the whole window (sampling always runs the plan, which the MAC check counts)",
    )
    ap.add_argument("--check-only", action="store_true", help="check the counts against fact, time nothing")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    rows = []
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        info = fact_info(args.fact, args.preset, method, args.layers)
        model = Policy(info)
        g = torch.Generator().manual_seed(1)
        obs = synthetic(info["config"], 1, g)
        mods = model.step_mods(info["config"]["sample_steps"])
        counts = check(model, info, obs, mods)
        row = dict(method=method, preset=args.preset, layers=model.n_layers, **counts, torch=torch.__version__)
        if not args.check_only:
            torch.set_num_threads(1)
            model.eval()
            row["sample_p50_ms"] = bench_sampling(model, obs, mods, args.iters, False)
            if method == "fact":
                row["rollout_p50_ms"] = bench_sampling(model, obs, mods, args.iters, True)
            if args.train_steps > 0:
                torch.set_num_threads(args.train_threads)
                model.train()
                if model.method == "fact":
                    model.force.tcn.full = args.tcn == "full"
                    row["train_tcn"] = args.tcn
                row["train_samples_per_s"] = bench_training(model, info["config"], args.batch, args.train_steps, 2)
                row["train_threads"] = args.train_threads
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"PyTorch {torch.__version__} eager replica, preset {args.preset}; counts checked against fact")
    print(f"{'method':<10} {'params':>10} {'GMAC/call':>10} {'p50 ms':>8} {'rollout':>8} {'samples/s':>10}")
    for r in rows:
        f = lambda k, fmt: format(r[k], fmt) if k in r else "-"  # noqa: E731
        print(f"{r['method']:<10} {r['params']:>10,} {r['sampling_macs'] / 1e9:>10.4f} {f('sample_p50_ms', '8.2f'):>8} {f('rollout_p50_ms', '8.2f'):>8} {f('train_samples_per_s', '10.1f'):>10}")


if __name__ == "__main__":
    main()
