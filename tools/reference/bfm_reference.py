#!/usr/bin/env python3
"""PyTorch reference of the frozen MaskedMimic-v1-family BFM (plus a Task Tokens task encoder).

Builds a randomly initialised model with the *ProtoMotions MaskedMimic v1 actor state-dict key
names*, runs it on random inputs and writes golden fixtures for the Rust runtime:

    DIR/checkpoint.safetensors   actor state dict (v1 key names; f32, counts i64 scalars)
    DIR/checkpoint.pt            torch.save of what ProtoMotions' PPO saves: {"actor": state_dict,
                                 "critic": ..., optimiser state, counters, None}  (small only)
    DIR/config.json              BfmConfig JSON (runtime/src/config.rs, docs/FORMAT.md)
    DIR/config.yaml              the keys of ProtoMotions' Hydra config.yaml the converter reads
    DIR/task_encoder.json        TaskEncoderConfig JSON without bfm_hash
    DIR/cases.safetensors        inputs and expected outputs of 4 cases

Usage:  python tools/reference/bfm_reference.py --config small|narrow|v1 --out DIR [--seed 0]

See tools/reference/README.md for the file contract.
"""

import argparse
import copy
import json
import math
import os
import sys

import torch
from torch import nn
from safetensors.torch import save_file

torch.set_num_threads(1)

# --------------------------------------------------------------------------------------------
# Configurations (BfmConfig JSON exactly as runtime/src/config.rs serialises it)
# --------------------------------------------------------------------------------------------

SMPL_BODY_NAMES = [
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    "L_Hand", "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
]
SMPL_PARENTS = [None, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 17, 11, 19, 20,
                21, 22]

# ProtoMotions names of the extra token encoders: the keys of the prior's `extra_inputs` in the
# MaskedMimic v1 experiment configuration (opt/masked_mimic/*.yaml; Task Tokens adds
# `inversion_obs`). v1 sorts extra inputs by these names, which gives the sequence order state,
# history, task, target_pose, text, object, terrain.
PM_NAMES = {
    "history": "historical_pose_obs",
    "task": "inversion_obs",
    "target_pose": "masked_mimic_target_poses",
    "text": "motion_text_embeddings",
    "object": "object_bounding_box_obs",
    "terrain": "terrain",
}


def self_obs_size(n):
    return 1 + 3 * (n - 1) + 6 * n + 3 * n + 3 * n


def tok(kind, count, input_size, widths, maskable):
    return {"kind": kind, "count": count, "input_size": input_size, "widths": list(widths),
            "normalized": True, "maskable": maskable}


def task_slot():
    return {"kind": "task", "count": 1, "input_size": 0, "widths": [], "normalized": True,
            "maskable": False}


def v1_config():
    bodies = [{"name": nm, "parent": p, "dofs": 0 if p is None else 3}
              for nm, p in zip(SMPL_BODY_NAMES, SMPL_PARENTS)]
    cond = ["L_Ankle", "R_Ankle", "Pelvis", "Head", "L_Hand", "R_Hand"]
    n = len(bodies)
    pre = [256, 256, 512]
    cfg = {
        "skeleton": {"bodies": bodies, "conditioning_bodies": cond, "head": "Head"},
        "tokens": [
            tok("state", 1, self_obs_size(n), pre, False),
            tok("history", 15, 9 * n + 1, pre, True),
            task_slot(),
            tok("target_pose", 11, (len(cond) + 1) * 26 + 2, pre, True),
            tok("text", 1, 512, pre, True),
            tok("object", 1, 37, pre, True),
            tok("terrain", 1, 256, pre, False),
        ],
        "transformer": {"d_model": 512, "heads": 4, "layers": 4, "feed_forward": 1024,
                        "layer_norm_eps": 1e-5},
        "prior_widths": [256, 128, 64],
        "latent_embed_widths": [256, 128, 64],
        "decoder_widths": [1024, 1024, 1024],
        "decoder_uses_terrain": True,
        "action_size": 69,
        "output_activation": "none",
        "obs_clamp": None,
        "norm_eps": 1e-5,
        "action_log_sigma": -2.9,
        "history_frames": 120,
        "history_stride": 8,
        "control_dt": 1.0 / 30.0,
    }
    task = {"task": "test_task", "input_size": 9, "widths": [512, 512, 512, 512],
            "obs_clamp": None, "norm_eps": 1e-5}
    return cfg, task, 5000  # 5000 = rows of the unused sinusoidal table


def small_config():
    bodies = [
        {"name": "Pelvis", "parent": None, "dofs": 0},
        {"name": "L_Ankle", "parent": 0, "dofs": 3},
        {"name": "R_Ankle", "parent": 0, "dofs": 3},
        {"name": "Head", "parent": 0, "dofs": 3},
        {"name": "R_Hand", "parent": 3, "dofs": 3},
    ]
    cond = ["L_Ankle", "Head", "R_Hand"]
    n = len(bodies)
    w = [24, 32]
    cfg = {
        "skeleton": {"bodies": bodies, "conditioning_bodies": cond, "head": "Head"},
        "tokens": [
            tok("state", 1, self_obs_size(n), w, False),           # 73
            tok("history", 3, 9 * n + 1, w, True),                 # 3 x 46
            task_slot(),
            tok("target_pose", 3, (len(cond) + 1) * 26 + 2, w, True),  # 3 x 106
            tok("text", 1, 16, w, True),
            tok("object", 1, 37, w, True),
            tok("terrain", 1, 16, w, False),
        ],
        "transformer": {"d_model": 32, "heads": 2, "layers": 2, "feed_forward": 48,
                        "layer_norm_eps": 1e-5},
        "prior_widths": [24, 16, 8],
        "latent_embed_widths": [24, 8],
        "decoder_widths": [40, 40],
        "decoder_uses_terrain": True,
        "action_size": 12,
        "output_activation": "tanh",
        "obs_clamp": 5.0,
        "norm_eps": 1e-5,
        "action_log_sigma": -2.9,
        "history_frames": 12,
        "history_stride": 4,
        "control_dt": 1.0 / 30.0,
    }
    task = {"task": "test_task", "input_size": 7, "widths": [32, 32], "obs_clamp": 5.0,
            "norm_eps": 1e-5}
    return cfg, task, 50


def narrow_config():
    """The SMPL skeleton and every v1 token count and input size, with a narrow two-head network:
    what the converter must read off the shapes alone (plus the heads from config.yaml)."""
    cfg, _, _ = v1_config()
    w = [24, 32]
    for g in cfg["tokens"]:
        if g["kind"] != "task":
            g["widths"] = list(w)
    cfg["transformer"] = {"d_model": 32, "heads": 2, "layers": 2, "feed_forward": 48,
                          "layer_norm_eps": 1e-5}
    cfg["prior_widths"] = [24, 16, 8]
    cfg["latent_embed_widths"] = [24, 8]
    cfg["decoder_widths"] = [40, 40]
    task = {"task": "test_task", "input_size": 9, "widths": [32, 32], "obs_clamp": None,
            "norm_eps": 1e-5}
    return cfg, task, 50


CONFIGS = {"small": small_config, "narrow": narrow_config, "v1": v1_config}


def hydra_config_yaml(cfg):
    """The part of the ProtoMotions run configuration (Hydra's config.yaml, saved beside each
    checkpoint) that the converter reads, at the keys ProtoMotions v1 uses."""
    tr = cfg["transformer"]
    clamp = "null" if cfg["obs_clamp"] is None else repr(float(cfg["obs_clamp"]))
    return (
        "# Written by tools/reference/bfm_reference.py: the keys of a ProtoMotions v1 run's\n"
        "# config.yaml that the converter reads (the real file has many more).\n"
        "algo:\n"
        "  config:\n"
        f"    obs_clamp_value: {clamp}\n"
        "    normalize_obs: true\n"
        "    models:\n"
        "      prior_pre_processor:\n"
        "        _target_: phys_anim.agents.models.transformer.TransformerWithNorm\n"
        "        config:\n"
        f"          latent_dim: {tr['d_model']}\n"
        "          type_embedding_dim: 0\n"
        f"          ff_size: {tr['feed_forward']}\n"
        f"          num_layers: {tr['layers']}\n"
        f"          num_heads: {tr['heads']}\n"
        "          dropout: 0\n"
        "          activation: ${algo.config.actor.config.activation}\n"
        "    actor:\n"
        "      config:\n"
        "        activation: relu\n"
    )


def check_config(cfg, task):
    n = len(cfg["skeleton"]["bodies"])
    d = cfg["transformer"]["d_model"]
    t = {g["kind"]: g for g in cfg["tokens"]}
    assert t["state"]["input_size"] == self_obs_size(n)
    assert t["history"]["count"] == cfg["history_frames"] // cfg["history_stride"]
    assert t["history"]["input_size"] == 9 * n + 1
    assert t["target_pose"]["input_size"] == (len(cfg["skeleton"]["conditioning_bodies"]) + 1) * 26 + 2
    for g in cfg["tokens"]:
        if g["kind"] != "task":
            assert g["widths"][-1] == d, g
    assert task["widths"][-1] == d
    assert cfg["action_size"] == sum(b["dofs"] for b in cfg["skeleton"]["bodies"])


# --------------------------------------------------------------------------------------------
# The model, with the ProtoMotions MaskedMimic v1 actor's module names
# --------------------------------------------------------------------------------------------

class RunningMeanStd(nn.Module):
    def __init__(self, size, eps, clamp):
        super().__init__()
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float32))
        self.register_buffer("var", torch.ones(size, dtype=torch.float32))
        self.register_buffer("count", torch.tensor(0, dtype=torch.int64))
        self.eps = eps
        self.clamp = clamp

    def forward(self, x):
        y = (x - self.mean) / torch.sqrt(self.var + self.eps)
        if self.clamp is not None:
            y = torch.clamp(y, -self.clamp, self.clamp)
        return y


def mlp_layers(in_size, widths):
    layers = []
    for i, w in enumerate(widths):
        layers.append(nn.Linear(in_size, w))
        if i + 1 < len(widths):
            layers.append(nn.ReLU())
        in_size = w
    return nn.Sequential(*layers)


class NormMLP(nn.Module):
    """`running_obs_norm` (optional) followed by `trunk` (Linear, ReLU, ..., Linear)."""

    def __init__(self, in_size, widths, normalized, eps, clamp):
        super().__init__()
        if normalized:
            self.running_obs_norm = RunningMeanStd(in_size, eps, clamp)
        else:
            self.running_obs_norm = None
        self.trunk = mlp_layers(in_size, widths)

    def forward(self, x):
        if self.running_obs_norm is not None:
            x = self.running_obs_norm(x)
        return self.trunk(x)


class SinusoidalTable(nn.Module):
    """Stored by the real checkpoint, used by no token (exercises unused-key handling)."""

    def __init__(self, max_len, d):
        super().__init__()
        pe = torch.zeros(max_len, d)
        pos = torch.arange(max_len, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.pe = nn.Parameter(pe[None].contiguous(), requires_grad=False)  # [1, max_len, d]


class TypeEmbedding(nn.Module):
    """v1's token-type embedding with `type_embedding_dim: 0`: a Linear with no outputs."""

    def __init__(self, groups):
        super().__init__()
        self.projection = nn.Linear(groups, 0)


class PriorTrunk(nn.Module):
    def __init__(self, cfg, task, pe_len):
        super().__init__()
        eps, clamp = cfg["norm_eps"], cfg["obs_clamp"]
        tr = cfg["transformer"]
        st = cfg["tokens"][0]
        assert st["kind"] == "state"
        self.obs_encoder = NormMLP(st["input_size"], st["widths"], st["normalized"], eps, clamp)
        extra = {}
        for g in cfg["tokens"][1:]:
            if g["kind"] == "task":
                extra[PM_NAMES["task"]] = NormMLP(task["input_size"], task["widths"], True,
                                                  task["norm_eps"], task["obs_clamp"])
            else:
                extra[PM_NAMES[g["kind"]]] = NormMLP(g["input_size"], g["widths"],
                                                     g["normalized"], eps, clamp)
        self.extra_input_models = nn.ModuleDict(extra)
        # v1 stores a type embedding of width 0 (one-hot over the token groups, no output), a
        # positional table and an output mapping that the prior does not use.
        self.type_embedding = TypeEmbedding(1 + len(extra))
        self.sequence_pos_encoder = SinusoidalTable(pe_len, tr["d_model"])
        self.output_mapping = mlp_layers(tr["d_model"], [1, cfg["prior_widths"][-1]])
        layer = nn.TransformerEncoderLayer(
            d_model=tr["d_model"], nhead=tr["heads"], dim_feedforward=tr["feed_forward"],
            dropout=0.0, activation="relu", layer_norm_eps=tr["layer_norm_eps"],
            batch_first=True, norm_first=False)
        self.seqTransEncoder = nn.TransformerEncoder(layer, num_layers=tr["layers"])


class VaePrior(nn.Module):
    def __init__(self, cfg, task, pe_len):
        super().__init__()
        self.trunk = PriorTrunk(cfg, task, pe_len)
        d = cfg["transformer"]["d_model"]
        self.output_models = nn.ModuleDict(
            {"mu": NormMLP(d, cfg["prior_widths"], False, 0.0, None)})


class MuModel(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        s = cfg["tokens"][0]["input_size"]
        self.running_obs_norm = RunningMeanStd(s, cfg["norm_eps"], cfg["obs_clamp"])
        latent = cfg["prior_widths"][-1]
        self.extra_input_models = nn.ModuleDict(
            {"vae_latent": NormMLP(latent, cfg["latent_embed_widths"], False, 0.0, None)})
        terrain = 0
        if cfg["decoder_uses_terrain"]:
            terrain = next(g["input_size"] for g in cfg["tokens"] if g["kind"] == "terrain")
        in_size = s + terrain + cfg["latent_embed_widths"][-1]
        self.trunk = mlp_layers(in_size, cfg["decoder_widths"] + [cfg["action_size"]])


class MaskedMimicActor(nn.Module):
    def __init__(self, cfg, task, pe_len):
        super().__init__()
        self.cfg = cfg
        self.vae_prior = VaePrior(cfg, task, pe_len)
        self.mu_model = MuModel(cfg)
        self.logstd = nn.Parameter(
            torch.full((cfg["action_size"],), cfg["action_log_sigma"], dtype=torch.float32),
            requires_grad=False)

    def build_sequence(self, inp, use_task):
        """Tokens [B, T, d] and key padding mask [B, T] (True = masked), in sequence order."""
        trunk = self.vae_prior.trunk
        toks = [trunk.obs_encoder(inp["self_obs"])[:, None, :]]
        B = inp["self_obs"].shape[0]
        dev = inp["self_obs"].device
        masks = [torch.zeros(B, 1, dtype=torch.bool, device=dev)]
        for g in self.cfg["tokens"][1:]:
            k = g["kind"]
            enc = trunk.extra_input_models[PM_NAMES[k]]
            if k == "task":
                if not use_task:
                    continue  # the notask sequence has no task slot at all
                toks.append(enc(inp["task_input"])[:, None, :])
                masks.append(torch.zeros(B, 1, dtype=torch.bool, device=dev))
                continue
            x = inp[k]
            if x.dim() == 2:
                x = x[:, None, :]
            toks.append(enc(x))
            if g["maskable"]:
                vis = inp[k + "_visible"]
                masks.append(vis == 0)
            else:
                masks.append(torch.zeros(B, x.shape[1], dtype=torch.bool, device=dev))
        return torch.cat(toks, dim=1), torch.cat(masks, dim=1)

    def decode(self, self_obs, terrain, z):
        mm = self.mu_model
        parts = [mm.running_obs_norm(self_obs)]
        if self.cfg["decoder_uses_terrain"]:
            parts.append(terrain)
        parts.append(mm.extra_input_models["vae_latent"](z))
        mu = mm.trunk(torch.cat(parts, dim=-1))
        if self.cfg["output_activation"] == "tanh":
            mu = torch.tanh(mu)
        return mu

    def forward(self, inp, use_task, trunk_impl="torch"):
        x, mask = self.build_sequence(inp, use_task)
        if trunk_impl == "torch":
            y = self.vae_prior.trunk.seqTransEncoder(x, src_key_padding_mask=mask)
        else:
            y = manual_encoder(self.vae_prior.trunk.seqTransEncoder, x, mask,
                               self.cfg["transformer"])
        z = self.vae_prior.output_models["mu"](y[:, 0])
        mu = self.decode(inp["self_obs"], inp["terrain"], z)
        return mu, z, x, y[:, 0]


def manual_encoder(enc, x, mask, tr):
    """Post-norm transformer encoder written out by hand (no PyTorch fast path)."""
    H = tr["heads"]
    eps = tr["layer_norm_eps"]
    B, T, d = x.shape
    hd = d // H
    for layer in enc.layers:
        a = layer.self_attn
        qkv = x @ a.in_proj_weight.t() + a.in_proj_bias
        q, k, v = qkv.split(d, dim=-1)
        q = q.view(B, T, H, hd).transpose(1, 2)
        k = k.view(B, T, H, hd).transpose(1, 2)
        v = v.view(B, T, H, hd).transpose(1, 2)
        s = (q @ k.transpose(-1, -2)) / math.sqrt(hd)
        s = s.masked_fill(mask[:, None, None, :], float("-inf"))
        p = torch.softmax(s, dim=-1)
        o = (p @ v).transpose(1, 2).reshape(B, T, d)
        o = o @ a.out_proj.weight.t() + a.out_proj.bias
        x = nn.functional.layer_norm(x + o, (d,), layer.norm1.weight, layer.norm1.bias, eps)
        f = torch.relu(x @ layer.linear1.weight.t() + layer.linear1.bias)
        f = f @ layer.linear2.weight.t() + layer.linear2.bias
        x = nn.functional.layer_norm(x + f, (d,), layer.norm2.weight, layer.norm2.bias, eps)
    return x


# --------------------------------------------------------------------------------------------
# Initialisation
# --------------------------------------------------------------------------------------------

def init_model(model, gen):
    def U(shape, bound):
        return (torch.rand(shape, generator=gen) * 2 - 1) * bound

    with torch.no_grad():
        for name, m in model.named_modules():
            if isinstance(m, nn.Linear):
                fan_in = m.weight.shape[1]
                # Kaiming-uniform for ReLU nets: keeps activations O(1) through deep MLPs.
                m.weight.copy_(U(m.weight.shape, math.sqrt(6.0 / fan_in)))
                m.bias.copy_(U(m.bias.shape, 0.2))
            elif isinstance(m, nn.MultiheadAttention):
                d = m.embed_dim
                m.in_proj_weight.copy_(U(m.in_proj_weight.shape, math.sqrt(3.0 / d)))
                m.in_proj_bias.copy_(U(m.in_proj_bias.shape, 0.2))
            elif isinstance(m, nn.LayerNorm):
                m.weight.copy_(1.0 + 0.2 * torch.randn(m.weight.shape, generator=gen))
                m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=gen))
            elif isinstance(m, RunningMeanStd):
                n = m.mean.shape[0]
                m.mean.copy_(0.3 * torch.randn(n, generator=gen))
                m.var.copy_(0.5 + 1.5 * torch.rand(n, generator=gen))
                m.count.fill_(int(torch.randint(1000, 10**9, (1,), generator=gen)))
        # Keep the action pre-activation O(1) so that tanh (when configured) is not saturated.
        model.mu_model.trunk[-1].weight.mul_(0.5)


# --------------------------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------------------------

B = 4
CASES = ["full_task", "masked_task", "full_notask", "masked_notask"]


def random_visibility(gen, rows, n):
    """uint8 [rows, n]; with n >= 2 every row has at least one visible and one masked token."""
    vis = torch.zeros(rows, n, dtype=torch.uint8)
    for r in range(rows):
        if n == 1:
            continue
        k = int(torch.randint(1, n, (1,), generator=gen))  # visible count in 1..n-1
        idx = torch.randperm(n, generator=gen)[:k]
        vis[r, idx] = 1
    return vis


def single_visibility(gen, rows):
    """uint8 [rows, 1] with both values present in the batch."""
    v = torch.tensor([1, 0] * (rows // 2) + [1] * (rows % 2), dtype=torch.uint8)
    return v[torch.randperm(rows, generator=gen)][:, None].contiguous()


def make_inputs(cfg, task, gen, masked, use_task):
    t = {g["kind"]: g for g in cfg["tokens"]}
    S = t["state"]["input_size"]

    def randn(*shape):
        return torch.randn(*shape, generator=gen)

    inp = {}
    so = randn(B, S)
    # A few outliers per row so that obs_clamp (when set) actually clamps.
    for r in range(B):
        idx = torch.randperm(S, generator=gen)[:3]
        so[r, idx] = torch.tensor([9.0, -11.0, 14.0])
    inp["self_obs"] = so
    inp["history"] = randn(B, t["history"]["count"], t["history"]["input_size"])
    if use_task:
        ti = randn(B, task["input_size"])
        ti[:, 0] = torch.tensor([12.0, -9.0, 0.5, 20.0])[:B]
        inp["task_input"] = ti
    inp["target_pose"] = randn(B, t["target_pose"]["count"], t["target_pose"]["input_size"])
    inp["text"] = randn(B, t["text"]["input_size"])
    inp["object"] = randn(B, t["object"]["input_size"])
    inp["terrain"] = randn(B, t["terrain"]["input_size"])
    for k in ["history", "target_pose", "text", "object"]:
        n = t[k]["count"]
        if not masked:
            inp[k + "_visible"] = torch.ones(B, n, dtype=torch.uint8)
        elif n == 1:
            inp[k + "_visible"] = single_visibility(gen, B)
        else:
            inp[k + "_visible"] = random_visibility(gen, B, n)
    return inp


def scramble_masked(inp, gen):
    """Copy of inp with the contents of every masked token replaced by large random values."""
    out = {k: v.clone() for k, v in inp.items()}
    for k in ["history", "target_pose", "text", "object"]:
        x = out[k]
        vis = out[k + "_visible"]
        x3 = x if x.dim() == 3 else x[:, None, :]
        noise = 10.0 * torch.randn(x3.shape, generator=gen)
        m = (vis == 0)[:, :, None].expand_as(x3)
        x3 = torch.where(m, noise, x3)
        out[k] = x3 if x.dim() == 3 else x3[:, 0, :]
    return out


def to(inp, dtype):
    return {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in inp.items()}


def protomotions_state_dict(actor_sd):
    """What ProtoMotions' PPO saves: the actor beside a critic, optimiser states, counters and
    `None` entries (the converter must find the actor among them)."""
    critic = nn.Linear(4, 1)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-3)
    critic(torch.ones(2, 4)).sum().backward()
    opt.step()
    return {
        "actor": actor_sd,
        "critic": critic.state_dict(),
        "critic_optimizer": opt.state_dict(),
        "epoch": 7,
        "step_count": 123456,
        "run_start_time": 1.7e9,
        "episode_reward_meter": None,
        "best_evaluated_score": None,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", choices=sorted(CONFIGS), default="small")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-pt", action="store_true", help="do not write checkpoint.pt")
    args = ap.parse_args()

    cfg, task, pe_len = CONFIGS[args.config]()
    check_config(cfg, task)
    os.makedirs(args.out, exist_ok=True)

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    model = MaskedMimicActor(cfg, task, pe_len)
    init_model(model, gen)
    model.eval()
    model64 = copy.deepcopy(model).double().eval()

    # ---- checkpoint --------------------------------------------------------------------------
    sd = model.state_dict()
    flat = {k: v.detach().clone().contiguous() for k, v in sd.items()}
    for k, v in flat.items():
        assert v.dtype in (torch.float32, torch.int64), (k, v.dtype)
        assert (v.dtype == torch.int64) == k.endswith(".count"), k
    save_file(flat, os.path.join(args.out, "checkpoint.safetensors"), metadata={"format": "pt"})
    if args.config == "small" and not args.no_pt:
        torch.save(protomotions_state_dict(sd), os.path.join(args.out, "checkpoint.pt"))
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    with open(os.path.join(args.out, "config.yaml"), "w") as f:
        f.write(hydra_config_yaml(cfg))
    with open(os.path.join(args.out, "task_encoder.json"), "w") as f:
        json.dump(task, f, indent=2)
        f.write("\n")
    n_params = sum(v.numel() for k, v in flat.items()
                   if v.dtype == torch.float32 and "sequence_pos_encoder" not in k
                   and "inversion_obs" not in k and k != "logstd")
    n_task = sum(v.numel() for k, v in flat.items()
                 if "inversion_obs" in k and v.dtype == torch.float32)
    print(f"[{args.config}] {len(flat)} tensors; inference-path floats (no task encoder, "
          f"no pe table, no logstd): {n_params}; task encoder floats: {n_task}")

    # ---- cases ---------------------------------------------------------------------------------
    sigma64 = math.exp(cfg["action_log_sigma"])
    out = {}
    worst = {"fast_vs_manual64": 0.0, "slow_vs_manual64": 0.0, "manual32_vs_manual64": 0.0}
    max_abs_mu = 0.0
    with torch.no_grad():
        for case in CASES:
            masked = case.startswith("masked")
            use_task = case.endswith("_task")
            inp = make_inputs(cfg, task, gen, masked, use_task)

            # Golden: float64 evaluation (f32 weights and inputs upcast exactly), manual trunk.
            mu64, z64, _, _ = model64(to(inp, torch.float64), use_task, trunk_impl="manual")

            # Cross-checks in float32: PyTorch's TransformerEncoder with and without the fast path,
            # and the manual trunk.
            torch.backends.mha.set_fastpath_enabled(True)
            mu_fast, _, _, _ = model(inp, use_task, trunk_impl="torch")
            torch.backends.mha.set_fastpath_enabled(False)
            mu_slow, _, _, _ = model(inp, use_task, trunk_impl="torch")
            torch.backends.mha.set_fastpath_enabled(True)
            mu_man, _, _, _ = model(inp, use_task, trunk_impl="manual")
            for key, m in [("fast_vs_manual64", mu_fast), ("slow_vs_manual64", mu_slow),
                           ("manual32_vs_manual64", mu_man)]:
                worst[key] = max(worst[key], float((m.double() - mu64).abs().max()))

            # Masked tokens must have no influence (exact with the manual trunk).
            if masked:
                inp2 = scramble_masked(inp, gen)
                mu64b, z64b, _, _ = model64(to(inp2, torch.float64), use_task,
                                            trunk_impl="manual")
                assert torch.equal(mu64, mu64b) and torch.equal(z64, z64b), \
                    f"{case}: masked tokens change mu (manual, f64)"
                mu_fast2, _, _, _ = model(inp2, use_task, trunk_impl="torch")
                d = float((mu_fast2 - mu_fast).abs().max())
                assert d < 1e-5, f"{case}: masked tokens change mu (torch) by {d}"
                # ... while visible tokens do matter.
                inp3 = {k: v.clone() for k, v in inp.items()}
                inp3["target_pose"] = inp3["target_pose"] + 1.0
                mu64c, _, _, _ = model64(to(inp3, torch.float64), use_task, trunk_impl="manual")
                assert float((mu64c - mu64).abs().max()) > 1e-4, "visible tokens have no effect"

            mu = mu64.float()
            z = z64.float()
            noise = torch.randn(mu.shape, generator=gen)
            action = (mu64 + sigma64 * noise.double()).float()
            a = action.double()
            log_prob = (-0.5 * ((a - mu64) / sigma64) ** 2 - cfg["action_log_sigma"]
                        - 0.5 * math.log(2 * math.pi)).sum(-1).float()
            max_abs_mu = max(max_abs_mu, float(mu.abs().max()))

            for k, v in inp.items():
                out[f"{case}.{k}"] = v.contiguous()
            out[f"{case}.mu"] = mu.contiguous()
            out[f"{case}.latent"] = z.contiguous()
            out[f"{case}.action"] = action.contiguous()
            out[f"{case}.log_prob"] = log_prob.contiguous()
            print(f"  {case}: max|mu| {float(mu.abs().max()):.4f}  "
                  f"mean|mu| {float(mu.abs().mean()):.4f}  max|z| {float(z.abs().max()):.4f}  "
                  f"log_prob {[round(x, 3) for x in log_prob.tolist()]}")

    # Does obs_clamp change anything? (only meaningful when it is set)
    if cfg["obs_clamp"] is not None:
        with torch.no_grad():
            m2 = copy.deepcopy(model64)
            for mod in m2.modules():
                if isinstance(mod, RunningMeanStd):
                    mod.clamp = None
            inp = {k[len("full_task."):]: v for k, v in out.items()
                   if k.startswith("full_task.") and k.count(".") == 1}
            inp = {k: v for k, v in inp.items()
                   if k not in ("mu", "latent", "action", "log_prob")}
            mu_nc, _, _, _ = m2(to(inp, torch.float64), True, trunk_impl="manual")
            dd = float((mu_nc.float() - out["full_task.mu"]).abs().max())
            print(f"  removing obs_clamp changes full_task.mu by up to {dd:.4f}")
            assert dd > 1e-3, "obs_clamp is not exercised"

    # One metadata key only: safetensors writes the metadata map in hash order, so several keys
    # would make the file bytes differ between runs.
    meta = {"reference": json.dumps({
        "generator": "tools/reference/bfm_reference.py", "config_name": args.config,
        "seed": args.seed, "cases": CASES, "config": cfg, "task_encoder": task})}
    save_file(out, os.path.join(args.out, "cases.safetensors"), metadata=meta)
    print(f"max |mu| over all cases: {max_abs_mu:.4f}")
    print("max |mu - golden| (golden = float64 manual trunk): "
          + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
    assert worst["fast_vs_manual64"] < 1e-3 and worst["slow_vs_manual64"] < 1e-3
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
