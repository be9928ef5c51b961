"""PyTorch eager reference for `tenma bench policy`: the same Tenma shapes and ops as
policies/src/tenma.rs (tokenizers, factorized or full encoder, AdaLN-zero DiT decoder with
aligned cross-attention, AdamW + EMA step, DDIM act), timed the same way.

A benchmark reference only, never a dependency: `tenma bench policy` runs it when
TENMA_BENCH_PYTHON names a python with torch. Weights are random; only the timing matters.

    python tenma_torch.py --config '<TenmaConfig JSON>' --batch 16 --reps 3 \
        --cameras 4 --tokens 256 --image 96 --prompt-tokens 16 --threads 2

prints one JSON line: {"act_s": ..., "train_step_s": ..., "threads": ..., "params": ...}.
"""

import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def sinusoidal(n, dim):
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / half)
    args = torch.arange(n, dtype=torch.float32)[:, None] * freqs[None]
    out = torch.cat([args.cos(), args.sin()], -1)
    return F.pad(out, (0, dim % 2))


def sinusoidal_grid(rows, cols, dim):
    half = dim // 2
    r = sinusoidal(rows, half)[:, None].expand(rows, cols, half)
    c = sinusoidal(cols, dim - half)[None].expand(rows, cols, dim - half)
    return torch.cat([r, c], -1).reshape(rows * cols, dim)


class Mlp(nn.Module):
    def __init__(self, i, h, o):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(i, h), nn.Linear(h, o)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Tokenizer(nn.Module):
    def __init__(self, i, d, eps):
        super().__init__()
        self.fc1, self.norm, self.fc2 = nn.Linear(i, d), nn.RMSNorm(d, eps=eps), nn.Linear(d, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.norm(self.fc1(x))))


class Attention(nn.Module):
    def __init__(self, d, heads, eps):
        super().__init__()
        self.h, self.hd = heads, d // heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.qn, self.kn = nn.RMSNorm(self.hd, eps=eps), nn.RMSNorm(self.hd, eps=eps)

    def kv(self, ctx):
        b, n, _ = ctx.shape
        k = self.kn(self.k(ctx).view(b, n, self.h, self.hd)).transpose(1, 2)
        v = self.v(ctx).view(b, n, self.h, self.hd).transpose(1, 2)
        return k, v

    def forward(self, x, ctx=None, mask=None, kv=None):
        b, n, d = x.shape
        k, v = kv if kv is not None else self.kv(x if ctx is None else ctx)
        q = self.qn(self.q(x).view(b, n, self.h, self.hd)).transpose(1, 2)
        # Eager math (scores, additive mask, softmax), as the candle model does.
        s = q @ k.transpose(-1, -2) / math.sqrt(self.hd)
        if mask is not None:
            s = s + mask
        out = s.softmax(-1) @ v
        return self.o(out.transpose(1, 2).reshape(b, n, d))


class AttnLayer(nn.Module):
    def __init__(self, d, heads, eps):
        super().__init__()
        self.norm, self.attn = nn.RMSNorm(d, eps=eps), Attention(d, heads, eps)

    def forward(self, x, ctx=None, mask=None, kv=None):
        return x + self.attn(self.norm(x), ctx, mask, kv)


class MlpLayer(nn.Module):
    def __init__(self, d, ratio, eps):
        super().__init__()
        self.norm, self.mlp = nn.RMSNorm(d, eps=eps), Mlp(d, ratio * d, d)

    def forward(self, x):
        return x + self.mlp(self.norm(x))


class FactorizedBlock(nn.Module):
    def __init__(self, d, heads, ratio, eps):
        super().__init__()
        self.temporal, self.state, self.language = (AttnLayer(d, heads, eps) for _ in range(3))
        self.mlp = MlpLayer(d, ratio, eps)

    def forward(self, x, lang, lmask, causal):
        b, t, s, d = x.shape
        xt = self.temporal(x.transpose(1, 2).reshape(b * s, t, d), mask=causal)
        xs = xt.view(b, s, t, d).transpose(1, 2).reshape(b * t, s, d)
        xs = self.state(xs)
        xf = self.language(xs.view(b, t * s, d), lang, lmask)
        return self.mlp(xf).view(b, t, s, d)


class FullBlock(nn.Module):
    def __init__(self, d, heads, ratio, eps):
        super().__init__()
        self.attn, self.mlp = AttnLayer(d, heads, eps), MlpLayer(d, ratio, eps)

    def forward(self, x, mask):
        return self.mlp(self.attn(x, mask=mask))


class DecoderBlock(nn.Module):
    def __init__(self, d, heads, ratio, eps):
        super().__init__()
        self.ada = nn.Linear(d, 6 * d)
        self.norm1, self.norm2 = nn.RMSNorm(d, eps=eps), nn.RMSNorm(d, eps=eps)
        self.self_attn = Attention(d, heads, eps)
        self.cross = AttnLayer(d, heads, eps)
        self.mlp = Mlp(d, ratio * d, d)

    def forward(self, x, c, kv, mask):
        m = self.ada(F.silu(c)).unsqueeze(1).chunk(6, -1)
        x = x + self.self_attn(self.norm1(x) * (1 + m[1]) + m[0]) * m[2]
        x = self.cross(x, mask=mask, kv=kv)
        return x + self.mlp(self.norm2(x) * (1 + m[4]) + m[3]) * m[5]


class PatchStem(nn.Module):
    """policies/src/encoders/patch_stem.rs: 2x2 pixel merges (linear, RMSNorm, ReLU) doubling the
    channels from `width`, one token per patch; optional spatial-softmax keypoints read off the
    4-pixel map."""

    def __init__(self, patch_size, width, keypoints, eps):
        super().__init__()
        steps, cin = patch_size.bit_length() - 1, 3
        self.merges = nn.ModuleList()
        for i in range(steps):
            cout = width << i
            self.merges.append(nn.Sequential(nn.Linear(4 * cin, cout), nn.RMSNorm(cout, eps=eps), nn.ReLU()))
            cin = cout
        self.out_channels = cin
        self.kp_step = min(2, steps) - 1
        self.keypoints = nn.Linear(width << self.kp_step, keypoints) if keypoints else None

    def forward(self, x):
        x = x.permute(0, 2, 3, 1)
        kp = None
        for i, merge in enumerate(self.merges):
            n, h, w, c = x.shape
            x = merge(x.reshape(n, h // 2, 2, w // 2, 2, c).permute(0, 1, 3, 2, 4, 5).reshape(n, h // 2, w // 2, 4 * c))
            if self.keypoints is not None and i == self.kp_step:
                h, w = h // 2, w // 2
                attn = self.keypoints(x).reshape(n, h * w, -1).transpose(1, 2).softmax(-1)
                ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
                kp = (attn @ torch.stack([xs.flatten(), ys.flatten()], 1)).reshape(n, -1)
        n, h, w, c = x.shape
        return x.reshape(n, h * w, c), kp


def additive(allowed):
    return (allowed.float() - 1.0) * 1e9


class Tenma(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, heads, ratio, eps = cfg["dim"], cfg["num_heads"], cfg["mlp_ratio"], cfg["norm_eps"]
        vision, language = cfg["vision"], cfg["language"]
        self.stem = None
        self.keypoint_tokenizer = None
        if vision["kind"] == "patch":
            vin = 3 * vision["patch_size"] ** 2
        elif vision["kind"] == "stem":
            self.stem = PatchStem(vision["patch_size"], vision["width"], vision.get("keypoints", 0), eps)
            vin = self.stem.out_channels
            if self.stem.keypoints is not None:
                self.keypoint_tokenizer = Tokenizer(2 * vision["keypoints"], d, eps)
        else:
            vin = vision["dim"]
        self.vision_tokenizer = Tokenizer(vin, d, eps)
        self.modality_token = nn.Parameter(torch.randn(d) * 0.02)
        self.proprio_tokenizer = Tokenizer(2 * cfg["proprio_dim"], d, eps)
        self.language_embedding = (
            nn.Embedding(language["vocab_size"], language["dim"]) if language["kind"] == "learned" else None
        )
        self.language_tokenizer = Tokenizer(language["dim"], d, eps)
        self.factorized = cfg["encoder_attention"] == "factorized"
        block = FactorizedBlock if self.factorized else FullBlock
        self.encoder = nn.ModuleList(block(d, heads, ratio, eps) for _ in range(cfg["encoder_layers"]))
        self.encoder_norm = nn.RMSNorm(d, eps=eps)
        self.action_embedder = Mlp(cfg["action_dim"], d, d)
        fd = cfg["timestep_freq_dim"]
        self.t_fc1, self.t_fc2 = nn.Linear(fd, d), nn.Linear(d, d)
        self.decoder = nn.ModuleList(DecoderBlock(d, heads, ratio, eps) for _ in range(cfg["decoder_layers"]))
        self.final_ada = nn.Linear(d, 2 * d)
        self.final_norm = nn.RMSNorm(d, eps=eps)
        self.head = Mlp(d, d, cfg["action_dim"])

    def camera_tokens(self, cam):
        if self.stem is not None:
            b, t, c, h, w = cam.shape
            tokens, kp = self.stem(cam.reshape(b * t, c, h, w) * 2.0 - 1.0)
            tokens = self.vision_tokenizer(tokens.reshape(b, t, -1, self.stem.out_channels))
            if self.cfg["vision"].get("grid_positions", False):
                p, d = self.cfg["vision"]["patch_size"], self.cfg["dim"]
                tokens = tokens + sinusoidal_grid(h // p, w // p, d).view(1, 1, -1, d)
            if kp is None:
                return tokens
            return torch.cat([tokens, self.keypoint_tokenizer(kp.reshape(b, t, 1, -1))], 2)
        if self.cfg["vision"]["kind"] == "patch":
            b, t, c, h, w = cam.shape
            p = self.cfg["vision"]["patch_size"]
            cam = cam.reshape(b * t, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
            cam = cam.reshape(b, t, (h // p) * (w // p), c * p * p) * 2.0 - 1.0
        return self.vision_tokenizer(cam)

    def encode(self, cams, proprio, prompt, pmask):
        b, t, p = proprio.shape
        d = self.cfg["dim"]
        modality = self.modality_token.view(1, 1, 1, d).expand(b, t, 1, d)
        parts = []
        for cam in cams:
            parts += [self.camera_tokens(cam), modality]
        mask = torch.ones(b, t, p)
        parts.append(self.proprio_tokenizer(torch.cat([proprio * mask, mask], 2)).unsqueeze(2))
        x = torch.cat(parts, 2)
        s = x.shape[2]
        x = x + sinusoidal(s, d).view(1, 1, s, d) + sinusoidal(t, d).view(1, t, 1, d)
        feats = self.language_embedding(prompt) if self.language_embedding is not None else prompt
        lang = self.language_tokenizer(feats)
        l = lang.shape[1]
        lang = lang + sinusoidal(l, d)
        if self.factorized:
            lmask = additive(pmask.view(b, 1, 1, l))
            causal = additive(torch.tril(torch.ones(t, t)))
            for blk in self.encoder:
                x = blk(x, lang, lmask, causal)
        else:
            n = l + t * s
            i = torch.arange(n)[:, None]
            j = torch.arange(n)[None]
            structural = (j < l) | ((i >= l) & ((j - l) // s <= (i - l) // s))
            keys = torch.cat([pmask, torch.ones(b, t * s)], 1)
            mask = additive(structural[None, None] * keys.view(b, 1, 1, n))
            seq = torch.cat([lang, x.reshape(b, t * s, d)], 1)
            for blk in self.encoder:
                seq = blk(seq, mask)
            x = seq[:, l:].reshape(b, t, s, d)
        return self.encoder_norm(x)

    def context(self, enc):
        b, t, s, d = enc.shape
        ctx = enc.reshape(b, t * s, d)
        kv = [blk.cross.attn.kv(ctx) for blk in self.decoder]
        n = self.cfg["action_horizon"]
        allowed = torch.zeros(n, t * s)
        for j in range(n):
            tau = j * t // n if self.cfg["obs_alignment"] == "chunked" else t - 1
            allowed[j, tau * s:(tau + 1) * s] = 1
        return kv, additive(allowed)

    def predict_noise(self, kv, mask, x_t, t):
        n, d = x_t.shape[1], self.cfg["dim"]
        x = self.action_embedder(x_t) + sinusoidal(n, d)
        fd = self.cfg["timestep_freq_dim"]
        half = fd // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / half)
        args = t[:, None] * freqs[None]
        c = self.t_fc2(F.silu(self.t_fc1(F.pad(torch.cat([args.cos(), args.sin()], -1), (0, fd % 2)))))
        for blk, kvb in zip(self.decoder, kv):
            x = blk(x, c, kvb, mask)
        m = self.final_ada(F.silu(c)).unsqueeze(1).chunk(2, -1)
        return self.head(self.final_norm(x) * (1 + m[1]) + m[0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--batch", type=int, help="training batch size (else --act-only)")
    ap.add_argument("--act-only", action="store_true")
    ap.add_argument("--reps", type=int, required=True)
    ap.add_argument("--cameras", type=int, required=True)
    ap.add_argument("--tokens", type=int, required=True, help="image tokens per camera (Tokens input)")
    ap.add_argument("--image", type=int, required=True, help="image side (Patch input)")
    ap.add_argument("--prompt-tokens", type=int, required=True)
    ap.add_argument("--threads", type=int, required=True)
    args = ap.parse_args()
    if (args.batch is None) != args.act_only:
        ap.error("give one of --batch and --act-only")
    torch.set_num_threads(args.threads)
    cfg = json.loads(args.config)
    torch.manual_seed(0)
    model = Tenma(cfg)
    h, n, a, p = cfg["obs_horizon"], cfg["action_horizon"], cfg["action_dim"], cfg["proprio_dim"]

    def inputs(b):
        if cfg["vision"]["kind"] in ("patch", "stem"):
            cams = [torch.rand(b, h, 3, args.image, args.image) for _ in range(args.cameras)]
        else:
            cams = [torch.randn(b, h, args.tokens, cfg["vision"]["dim"]) for _ in range(args.cameras)]
        if cfg["language"]["kind"] == "learned":
            prompt = torch.zeros(b, args.prompt_tokens, dtype=torch.long)
        else:
            prompt = torch.randn(b, args.prompt_tokens, cfg["language"]["dim"])
        return cams, torch.rand(b, h, p) * 2 - 1, prompt, torch.ones(b, args.prompt_tokens)

    steps = cfg["sampler"]["num_inference_steps"]
    abar = torch.rand(cfg["train_timesteps"]).sort(descending=True).values.clamp(1e-4, 1.0)

    def act(cams, proprio, prompt, pmask):
        with torch.no_grad():
            kv, mask = model.context(model.encode(cams, proprio, prompt, pmask))
            x = torch.randn(proprio.shape[0], n, a)
            ts = list(range(0, cfg["train_timesteps"], cfg["train_timesteps"] // steps))[::-1]
            for i, t in enumerate(ts):
                eps = model.predict_noise(kv, mask, x, torch.full((x.shape[0],), float(t)))
                ab = abar[t]
                ab_prev = abar[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
                x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)
                x = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
        return x

    one = inputs(1)
    act(*one)
    act_times = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        act(*one)
        act_times.append(time.perf_counter() - t0)

    params = list(model.parameters())
    med = lambda v: sorted(v)[len(v) // 2]
    if args.act_only:
        print(json.dumps({"act_s": med(act_times), "threads": torch.get_num_threads(), "params": sum(q.numel() for q in params)}))
        return
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    ema = [q.detach().clone() for q in params]
    cams, proprio, prompt, pmask = inputs(args.batch)
    action = torch.rand(args.batch, n, a) * 2 - 1

    copies = cfg["noise_samples"]
    target = action.repeat_interleave(copies, 0)

    def train_step():
        # `noise_samples` noisy copies of each window's chunk share the window's encoding.
        kv, mask = model.context(model.encode(cams, proprio, prompt, pmask))
        kv = [tuple(z.repeat_interleave(copies, 0) for z in kvb) for kvb in kv]
        t = torch.randint(0, cfg["train_timesteps"], (args.batch * copies,))
        noise = torch.randn_like(target)
        ab = abar[t].view(-1, 1, 1)
        x_t = ab.sqrt() * target + (1 - ab).sqrt() * noise
        loss = F.mse_loss(model.predict_noise(kv, mask, x_t, t.float()), noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(ema, [q.detach() for q in params], 1e-4)
        return loss.item()

    train_step()
    train_times = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        train_step()
        train_times.append(time.perf_counter() - t0)
    print(json.dumps({
        "act_s": med(act_times),
        "train_step_s": med(train_times),
        "threads": torch.get_num_threads(),
        "params": sum(q.numel() for q in params),
    }))


if __name__ == "__main__":
    main()
