# Experiment (not part of the build): the original EC-Diffuser denoiser and training, re-implemented in
# PyTorch from ec-diffuser-spec, trained on our ground-truth PushCube windows, to tell whether slow
# learning is the method or our port. Needs torch + safetensors; run from the repository root:
#   python docs/experiments/torch_gt_training.py --steps 4000 [--lr 2e-4] [--pos-std 1.0]
# Prints the first-action L1 error of full DDPM sampling on held-out episodes every 500 steps.
# Faithful PyTorch EC-Diffuser (spec) on our GT windows: how fast does the original learn?
import sys, math, time, glob, warnings, argparse
warnings.filterwarnings('ignore')
import torch, torch.nn as nn
from safetensors.torch import load_file
p = argparse.ArgumentParser()
p.add_argument('--data', default='data/reproduce-quick/demos-push-cube-1')
p.add_argument('--lr', type=float, default=2e-4)
p.add_argument('--steps', type=int, default=6000)
p.add_argument('--width', type=int, default=128); p.add_argument('--layers', type=int, default=4); p.add_argument('--heads', type=int, default=4)
p.add_argument('--idle-tail', type=int, default=3)
p.add_argument('--pos-std', type=float, default=0.02)
p.add_argument('--enc-std', type=float, default=0.02)
a = p.parse_args()
torch.manual_seed(0); torch.set_num_threads(2)
fs = sorted(glob.glob(a.data + '/core-*.safetensors'))
S, G, Ac = [], [], []
for f in fs:
    d = load_file(f); S.append(d['states']); G.append(d['goal_state']); Ac.append(d['actions'])
S = torch.cat(S); G = torch.cat(G); Ac = torch.cat(Ac)   # [E,T,K,F], [E,K,F], [E,T,A]
E, T, K, F_ = S.shape; A = Ac.shape[-1]; H = 5
ent = torch.cat([S.reshape(-1, F_), G.reshape(-1, F_)])
emin, emax = ent.min(0).values, ent.max(0).values
same = emin == emax; emin[same] -= 1; emax[same] += 1
amin, amax = Ac.reshape(-1, A).min(0).values, Ac.reshape(-1, A).max(0).values
nS = (2 * (S - emin) / (emax - emin) - 1).reshape(E, T, K * F_)
nG = (2 * (G - emin) / (emax - emin) - 1).reshape(E, K * F_)
nA = 2 * (Ac - amin) / (amax - amin) - 1
zeroA = 2 * (0 - amin) / (amax - amin) - 1
X = A + K * F_
# follow windows.rs: rows s..e-2 real, then goal rows with zero action
def window(e, s):
    end = min(s + H, T); rows = []
    for r in range(H):
        t = s + r
        if t < end - 1: rows.append(torch.cat([nA[e, t], nS[e, t]]))
        else: rows.append(torch.cat([zeroA, nG[e]]))
    return torch.stack(rows)
idx = []
for e in range(E):
    act = (Ac[e].abs() > 1e-3).any(-1).nonzero()
    last = int(act.max()) + 1 if len(act) else 0
    starts = max(1, min(last + a.idle_tail, T - 1))
    idx += [(e, s) for s in range(starts)]
W = torch.stack([window(e, s) for e, s in idx]); EP = torch.tensor([e for e, _ in idx])
tr, te = EP < 425, EP >= 425
Wtr, Wte = W[tr], W[te]
print('windows', len(W), 'train', len(Wtr), 'test', len(Wte), flush=True)
# schedule
Ts = 5; s_ = 0.008; n = Ts + 1
xs = torch.linspace(0, n, n, dtype=torch.float64)
ab = torch.cos(((xs / n) + s_) / (1 + s_) * math.pi / 2) ** 2; ab = ab / ab[0]
betas = (1 - ab[1:] / ab[:-1]).clamp(0, 0.999)
alphas = 1 - betas; ac = torch.cumprod(alphas, 0); acp = torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
c1 = (betas * acp.sqrt() / (1 - ac)).float(); c2 = ((1 - acp) * alphas.sqrt() / (1 - ac)).float()
pv = (betas * (1 - acp) / (1 - ac)); plv = torch.log(torch.cat([pv[1:2], pv[1:]]).clamp(min=1e-20)).float()
sac, s1ac = ac.sqrt().float(), (1 - ac).sqrt().float()
D, L, NH, P = a.width, a.layers, a.heads, K
def mlp(i, h, o): return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, o))
class Block(nn.Module):
    def __init__(s):
        super().__init__()
        s.ln1 = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6); s.ln2 = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        s.q = nn.Linear(D, D, bias=False); s.k = nn.Linear(D, D, bias=False); s.v = nn.Linear(D, D, bias=False); s.o = nn.Linear(D, D, bias=False)
        s.mlp = mlp(D, 4 * D, D); s.mod = nn.ModuleList([nn.Linear(D, D) for _ in range(6)])
    def attn(s, x):
        B, T_, _ = x.shape
        q, k, v = (f(x).view(B, T_, NH, D // NH).transpose(1, 2) for f in (s.q, s.k, s.v))
        y = ((q @ k.transpose(-2, -1)) / math.sqrt(D // NH)).softmax(-1) @ v
        return s.o(y.transpose(1, 2).reshape(B, T_, D))
    def forward(s, x, c):
        B, N, H_, _ = x.shape
        sm, bm, s2, b2, gm, g2 = (m(c)[:, None] for m in s.mod)
        h = s.ln1(x) * (1 + sm) + bm
        x = x + gm * s.attn(h.reshape(B, N * H_, D)).view(B, N, H_, D)
        h = s.ln2(x) * (1 + s2) + b2
        return x + g2 * s.mlp(h)
class Tr(nn.Module):
    def __init__(s):
        super().__init__()
        s.pos = nn.Parameter(torch.zeros(1, 1, H, D)); s.blocks = nn.ModuleList([Block() for _ in range(L)])
        s.fln = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6); s.fg = nn.Linear(D, D); s.fb = nn.Linear(D, D); s.head = nn.Linear(D, D, bias=False)
        s.apply(s._init)
        nn.init.normal_(s.pos, 0, a.pos_std)
    def _init(s, m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.02)
            if m.bias is not None: nn.init.zeros_(m.bias)
class Denoiser(nn.Module):
    def __init__(s):
        super().__init__()
        s.ap = mlp(A, D, D); s.pp = mlp(F_, D, D)
        s.aenc = nn.Parameter(a.enc_std * torch.randn(1, 1, D)); s.v1 = nn.Parameter(a.enc_std * torch.randn(1, 1, 1, D))
        s.tm = nn.Sequential(nn.Linear(D, 4 * D), nn.GELU(), nn.Linear(4 * D, D))
        s.tr = Tr(); s.ad = mlp(D, D, A); s.pd = mlp(D, D, F_)
    def temb(s, t):
        half = D // 2
        fr = torch.exp(-math.log(10000) * torch.arange(half) / (half - 1))
        e = t[:, None].float() * fr[None]
        return torch.cat([e.sin(), e.cos()], -1)
    def forward(s, x, t):
        B = x.shape[0]
        act, part = x[..., :A], x[..., A:].reshape(B, H, P, F_)
        at = s.ap(act) + s.aenc
        pt = s.pp(part) + s.v1
        te = s.tm(s.temb(t))
        tok = torch.cat([at[:, :, None], pt], 2) + te[:, None, None]
        tok = tok.permute(0, 2, 1, 3) + s.tr.pos
        c = at + te[:, None]
        for b in s.tr.blocks: tok = b(tok, c)
        tok = s.tr.fln(tok) * (1 + s.tr.fg(c)[:, None]) + s.tr.fb(c)[:, None]
        tok = s.tr.head(tok).permute(0, 2, 1, 3)
        return torch.cat([s.ad(tok[:, :, 0]), s.pd(tok[:, :, 1:]).reshape(B, H, P * F_)], -1)
m = Denoiser()
print('params', sum(q.numel() for q in m.parameters()), flush=True)
opt = torch.optim.Adam(m.parameters(), lr=a.lr)
w = torch.ones(H, X); w[0, :A] = 10
def cond(x, x0):
    x = x.clone(); x[:, 0, A:] = x0[:, 0, A:]; x[:, H - 1, A:] = x0[:, H - 1, A:]; return x
def sample(x0):
    with torch.no_grad():
        x = cond(torch.randn_like(x0), x0)
        for i in reversed(range(Ts)):
            xh = m(x, torch.full((len(x0),), i))
            mean = c1[i] * xh + c2[i] * x
            x = mean + (torch.exp(0.5 * plv[i]) * torch.randn_like(x) if i > 0 else 0)
            x = cond(x, x0)
    return x
def evaluate(Wx):
    out = sample(Wx)
    return (out[:, 0, :A] - Wx[:, 0, :A]).abs().mean(0).tolist()
print('test mean |a0| (normalized, vs 0 raw) per dim', (Wte[:, 0, :A] - zeroA).abs().mean(0).tolist(), flush=True)
t0 = time.time()
for step in range(a.steps + 1):
    tot = 0; a0l = 0
    for _ in range(2):
        i = torch.randint(0, len(Wtr), (32,))
        x0 = Wtr[i]; t = torch.randint(0, Ts, (32,))
        xt = cond(sac[t][:, None, None] * x0 + s1ac[t][:, None, None] * torch.randn_like(x0), x0)
        out = cond(m(xt, t), x0)
        err = (out - x0).abs()
        loss = (err * w).mean() / 2; loss.backward(); tot += float(loss); a0l += float(err[:, 0, :A].mean()) / 2
    opt.step(); opt.zero_grad()
    if step % 500 == 0:
        print(f'step {step} loss {tot:.4f} a0 {a0l:.4f} test a0 err per dim {[round(v,3) for v in evaluate(Wte)]} train {[round(v,3) for v in evaluate(Wtr[:800])]} {time.time()-t0:.0f}s', flush=True)
