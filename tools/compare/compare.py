#!/usr/bin/env python3
"""Latency and agreement of our engine, ONNX Runtime and PyTorch on the same weights and inputs,
one thread each, all in one run.

    python tools/compare/compare.py [--batches 1,8,64,256] [--cases a,b] [--budget-s 3] [--work DIR]
        [--bfm models/bfm.safetensors --encoder models/direction.safetensors] [--kernel avx2]

1. Builds and runs `cargo run --release --example engine_latency -- --json --write DIR`: a
   randomly initialised v1 BFM and task encoder (fixed seeds), or the given model files (e.g. the
   bundled, game-size ones), the inputs (256 characters; batch B takes the first B rows), our
   timings and our action means.
2. Rebuilds the same model in PyTorch from the written BFM file (stock `nn.TransformerEncoder`,
   post-norm, the full 31-token sequence with a key-padding mask, as MaskedMimic runs it), exports
   it to ONNX (dynamic batch), and a second ONNX model that keeps only the token groups that are
   visible in the case ("ORT pruned": what a hand-specialised export could do).
3. Checks that every runtime's action means agree with ours, times each (3 warm-up steps, then
   steps for --budget-s seconds, at least 10) and prints a table of medians, p99 and ratios.

Every group input is [B, count, input] (text, object and terrain have count 1).

Case a: Task Tokens only (state + 15 history + task; v1's terrain token is never masked, so it is
visible too: 18 tokens). Case b: the same + 2 target-pose tokens (20 tokens).

The table's heading names the CPU, its vector instruction sets and the kernel our engine ran, so
that results from different machines are never compared as if they were one.

Requires torch, onnx, onnxruntime, safetensors (pip install torch onnx onnxruntime safetensors).
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import torch  # noqa: E402
from torch import nn  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

torch.set_num_threads(1)
torch.set_num_interop_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
INPUT_ORDER = ["self_obs", "history", "history_visible", "task_input", "target_pose",
               "target_pose_visible", "text", "text_visible", "object", "object_visible", "terrain"]


def read_bfm(path):
    """(config dict, {name: np.ndarray}) of a tasktokens safetensors file."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
    config = json.loads(header["__metadata__"]["tasktokens.config"])
    return config, load_file(path)


class NormMLP(nn.Module):
    def __init__(self, w, prefix, n_layers, normalized, eps, clamp):
        super().__init__()
        p = (prefix + ".") if prefix else ""
        self.normalized = normalized
        self.clamp = clamp
        if normalized:
            self.register_buffer("mean", torch.tensor(w[p + "norm.mean"]))
            self.register_buffer("std", torch.sqrt(torch.tensor(w[p + "norm.var"]) + eps))
        layers = []
        for i in range(n_layers):
            wt = torch.tensor(w[f"{p}mlp.{i}.weight"])
            lin = nn.Linear(wt.shape[1], wt.shape[0])
            with torch.no_grad():
                lin.weight.copy_(wt)
                lin.bias.copy_(torch.tensor(w[f"{p}mlp.{i}.bias"]))
            layers.append(lin)
        self.layers = nn.ModuleList(layers)

    def forward(self, x):
        if self.normalized:
            x = (x - self.mean) / self.std
            if self.clamp is not None:
                x = torch.clamp(x, -self.clamp, self.clamp)
        n = len(self.layers)
        for i, lin in enumerate(self.layers):
            x = lin(x)
            if i + 1 < n:
                x = torch.relu(x)
        return x


class TorchBfm(nn.Module):
    """The BFM of docs/FORMAT.md with a stock post-norm nn.TransformerEncoder.

    `keep` maps a token kind to how many of its leading tokens enter the sequence (None: all, with
    the key-padding mask). A kind mapped to 0 is left out of the sequence."""

    def __init__(self, cfg, w, tcfg, tw, keep=None):
        super().__init__()
        self.cfg = cfg
        self.keep = keep or {}
        eps, clamp = cfg["norm_eps"], cfg["obs_clamp"]
        enc = {}
        for g in cfg["tokens"]:
            k = g["kind"]
            if k == "task":
                enc[k] = NormMLP(tw, "", len(tcfg["widths"]), True, tcfg["norm_eps"], tcfg["obs_clamp"])
            else:
                enc[k] = NormMLP(w, f"tokens.{k}", len(g["widths"]), g["normalized"], eps, clamp)
        self.enc = nn.ModuleDict(enc)
        tr = cfg["transformer"]
        layer = nn.TransformerEncoderLayer(tr["d_model"], tr["heads"], tr["feed_forward"], dropout=0.0,
                                           activation="relu", layer_norm_eps=tr["layer_norm_eps"],
                                           batch_first=True, norm_first=False)
        self.trunk = nn.TransformerEncoder(layer, tr["layers"], enable_nested_tensor=True)
        with torch.no_grad():
            for l, lay in enumerate(self.trunk.layers):
                p = f"trunk.layers.{l}."
                T = lambda n: torch.tensor(w[p + n])  # noqa: E731
                lay.self_attn.in_proj_weight.copy_(T("self_attn.in_proj.weight"))
                lay.self_attn.in_proj_bias.copy_(T("self_attn.in_proj.bias"))
                lay.self_attn.out_proj.weight.copy_(T("self_attn.out_proj.weight"))
                lay.self_attn.out_proj.bias.copy_(T("self_attn.out_proj.bias"))
                lay.linear1.weight.copy_(T("ff.0.weight"))
                lay.linear1.bias.copy_(T("ff.0.bias"))
                lay.linear2.weight.copy_(T("ff.1.weight"))
                lay.linear2.bias.copy_(T("ff.1.bias"))
                for nm in ["norm1", "norm2"]:
                    getattr(lay, nm).weight.copy_(T(nm + ".weight"))
                    getattr(lay, nm).bias.copy_(T(nm + ".bias"))
        self.prior = NormMLP(w, "prior", len(cfg["prior_widths"]), False, 0, None)
        self.latent_embed = NormMLP(w, "latent_embed", len(cfg["latent_embed_widths"]), False, 0, None)
        self.decoder = NormMLP(w, "decoder", len(cfg["decoder_widths"]) + 1, True, eps, clamp)

    def forward(self, self_obs, history, history_visible, task_input, target_pose, target_pose_visible,
                text, text_visible, object, object_visible, terrain):
        x = {"history": (history, history_visible), "target_pose": (target_pose, target_pose_visible),
             "text": (text, text_visible), "object": (object, object_visible),
             "terrain": (terrain, None)}
        B = self_obs.shape[0]
        toks, masks = [], []
        for g in self.cfg["tokens"]:
            k = g["kind"]
            n = self.keep.get(k)
            if n == 0:
                continue
            if k == "state":
                toks.append(self.enc[k](self_obs)[:, None, :])
                masks.append(torch.zeros(B, 1, dtype=torch.bool))
            elif k == "task":
                toks.append(self.enc[k](task_input)[:, None, :])
                masks.append(torch.zeros(B, 1, dtype=torch.bool))
            else:
                v, vis = x[k]
                if n is not None:
                    v = v[:, :n]
                    vis = None if vis is None else vis[:, :n]
                toks.append(self.enc[k](v))
                masks.append(torch.zeros(B, v.shape[1], dtype=torch.bool) if vis is None else vis == 0)
        h = self.trunk(torch.cat(toks, 1), src_key_padding_mask=torch.cat(masks, 1))
        z = self.prior(h[:, 0])
        parts = [self.decoder_norm(self_obs)]
        if self.cfg["decoder_uses_terrain"]:
            parts.append(terrain[:, 0])
        parts.append(self.latent_embed(z))
        mu = self.decoder_mlp(torch.cat(parts, -1))
        if self.cfg["output_activation"] == "tanh":
            mu = torch.tanh(mu)
        return mu

    def decoder_norm(self, s):
        d = self.decoder
        y = (s - d.mean) / d.std
        return y if d.clamp is None else torch.clamp(y, -d.clamp, d.clamp)

    def decoder_mlp(self, x):
        n = len(self.decoder.layers)
        for i, lin in enumerate(self.decoder.layers):
            x = lin(x)
            if i + 1 < n:
                x = torch.relu(x)
        return x


def export_onnx(model, example, path):
    names = INPUT_ORDER
    args = tuple(torch.tensor(example[n]) for n in names)
    dyn = {n: {0: "batch"} for n in names}
    dyn["mu"] = {0: "batch"}
    try:
        torch.onnx.export(model, args, path, input_names=names, output_names=["mu"], dynamic_axes=dyn,
                          opset_version=17, dynamo=False)
    except Exception as e:  # the legacy exporter may be gone: use the dynamo one
        print(f"legacy ONNX export failed ({e}); using dynamo export", file=sys.stderr)
        batch = torch.export.Dim("batch", min=1, max=4096)
        torch.onnx.export(model, args, path, input_names=names, output_names=["mu"],
                          dynamic_shapes={n: {0: batch} for n in names}, dynamo=True)


def cpu_description():
    """The CPU's model name and the vector instruction sets it has (Linux /proc/cpuinfo)."""
    name, flags = "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and name == "unknown CPU":
                    name = value.strip()
                elif key.strip() in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    sets = [s for s in ["avx512f", "avx512_bf16", "avx2", "fma", "f16c", "asimd"] if s in flags]
    return f"{name}, {os.cpu_count()} logical CPUs, {'+'.join(sets) or 'no AVX2/AVX-512/NEON flags'}"


def timed(fn, budget):
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    fn()
    est = time.perf_counter() - t0
    iters = int(min(max(budget / max(est, 1e-6), 10), 2000))
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    pct = lambda q: ts[min(len(ts) - 1, int(round((len(ts) - 1) * q)))]  # noqa: E731
    return pct(0.5), pct(0.99)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,8,64,256")
    ap.add_argument("--cases", default="a,b")
    ap.add_argument("--budget-s", type=float, default=3.0)
    ap.add_argument("--work", default=None, help="folder for the model, inputs and ONNX files")
    ap.add_argument("--storage", default="f32", help="our weight storage: f32, f16 or bf16")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    ap.add_argument("--bfm", default=None, help="a BFM file to time instead of the random v1 model")
    ap.add_argument("--encoder", default=None, help="the task encoder to use with --bfm")
    ap.add_argument("--kernel", default=None, help="force our kernel (avx512, avx2, neon, portable)")
    a = ap.parse_args()
    batches = [int(b) for b in a.batches.split(",")]
    cases = a.cases.split(",")
    work = a.work or tempfile.mkdtemp(prefix="tt-compare-")
    os.makedirs(work, exist_ok=True)

    import onnxruntime as ort

    cmd = ["cargo", "run", "--release", "--quiet", "--example", "engine_latency", "--", "--json",
           "--write", work, "--batches", a.batches, "--cases", a.cases, "--budget-s", str(a.budget_s),
           "--storage", a.storage]
    if (a.bfm is None) != (a.encoder is None):
        ap.error("--bfm and --encoder go together")
    if a.bfm:
        cmd += ["--bfm", os.path.abspath(a.bfm), "--encoder", os.path.abspath(a.encoder)]
    if a.kernel:
        cmd += ["--kernel", a.kernel]
    print("$ " + " ".join(cmd), file=sys.stderr)
    out = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True).stdout
    ours = {(r["case"], r["batch"]): r for r in map(json.loads, filter(None, out.splitlines()))}
    ours_mu = load_file(os.path.join(work, "ours.safetensors"))

    cfg, w = read_bfm(os.path.join(work, "bfm.safetensors"))
    tcfg, tw = read_bfm(os.path.join(work, "task.safetensors"))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL

    rows = []
    for case in cases:
        inputs = load_file(os.path.join(work, f"inputs_{case}.safetensors"))
        full = TorchBfm(cfg, w, tcfg, tw).eval()
        n_tp = int(inputs["target_pose_visible"][0].sum())
        pruned = TorchBfm(cfg, w, tcfg, tw, keep={"target_pose": n_tp, "text": 0, "object": 0}).eval()
        small = {k: v[:2] for k, v in inputs.items()}
        sessions = {}
        for name, model in [("ort", full), ("ort_pruned", pruned)]:
            path = os.path.join(work, f"bfm_{case}_{name}.onnx")
            export_onnx(model, small, path)
            sessions[name] = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        for b in batches:
            feed = {k: np.ascontiguousarray(inputs[k][:b]) for k in INPUT_ORDER}
            targs = tuple(torch.tensor(feed[k]) for k in INPUT_ORDER)
            mine = ours_mu[f"{case}.mu.{b}"]
            row = {"case": case, "batch": b, "tokens": ours[(case, b)]["tokens"],
                   "kernel": ours[(case, b)]["kernel"], "cpu": cpu_description(),
                   "ours": (ours[(case, b)]["median_ms"], ours[(case, b)]["p99_ms"])}
            for name, sess in sessions.items():
                # An export drops the inputs its graph does not use (the pruned groups).
                f = {i.name: feed[i.name] for i in sess.get_inputs()}
                mu = sess.run(["mu"], f)[0]
                row[name + "_diff"] = float(np.abs(mu - mine).max())
                row[name] = timed(lambda: sess.run(["mu"], f), a.budget_s)
            with torch.inference_mode():
                mu = full(*targs).numpy()
                row["torch_diff"] = float(np.abs(mu - mine).max())
                row["torch"] = timed(lambda: full(*targs), a.budget_s)
            rows.append(row)
            print(f"case {case} B={b}: done", file=sys.stderr)

    kernels = sorted({r["kernel"] for r in ours.values()})
    tr = cfg["transformer"]
    seq = sum(g["count"] for g in cfg["tokens"])
    model = os.path.basename(a.bfm) if a.bfm else "random MaskedMimic v1"
    print(f"\nCPU: {cpu_description()}. Model: {model} (d_model {tr['d_model']}, {tr['layers']} "
          f"layers, feed-forward {tr['feed_forward']}).")
    print(f"ours: lean engine ({a.storage} weights, {'/'.join(kernels)} kernel); ort: ONNX Runtime "
          f"{ort.__version__}, full {seq}-token masked sequence; ort_pruned: ONNX Runtime on only the visible groups; torch: "
          f"PyTorch {torch.__version__} stock TransformerEncoder (inference mode, nested-tensor fast "
          f"path). One thread each. Milliseconds per step.\n")
    print("| case | B | tokens | ours median | ours p99 | ORT median | ORT p99 | ORT pruned median "
          "| PyTorch median | PyTorch p99 | ORT / ours | ORT pruned / ours | PyTorch / ours | max diff vs ours |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        o = r["ours"][0]
        diff = max(r["ort_diff"], r["ort_pruned_diff"], r["torch_diff"])
        print(f"| {r['case']} | {r['batch']} | {r['tokens']} | {o:.3f} | {r['ours'][1]:.3f} | "
              f"{r['ort'][0]:.3f} | {r['ort'][1]:.3f} | {r['ort_pruned'][0]:.3f} | {r['torch'][0]:.3f} | "
              f"{r['torch'][1]:.3f} | {r['ort'][0] / o:.2f}x | {r['ort_pruned'][0] / o:.2f}x | "
              f"{r['torch'][0] / o:.2f}x | {diff:.1e} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    worst = max(max(r["ort_diff"], r["ort_pruned_diff"], r["torch_diff"]) for r in rows)
    limit = 1e-4 if a.storage == "f32" else 1e-1
    if worst > limit:
        print(f"\nOUTPUTS DISAGREE: max abs diff {worst:.2e} > {limit}", file=sys.stderr)
        sys.exit(1)
    print(f"\nall outputs agree with ours within {worst:.1e} (max abs diff)")


if __name__ == "__main__":
    main()
