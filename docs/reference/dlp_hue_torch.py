# Out-of-tree PyTorch check for docs/ARCHITECTURE.md, "DLP", "The same slowness in PyTorch".
# Not part of the build and not needed by the pipeline. Needs torch
# (`python3 -m venv VENV && VENV/bin/pip install torch`).
#
# The cpu-preset glimpse autoencoder (the features encoder and the particle decoder of
# dlp-spec §5.4 and §6, written from the spec, not from our Rust code) trained alone on 16x16
# glimpses of the synthetic squares of `crates/ec-dlp/examples/hue.rs` (four saturated 5-pixel
# squares on light grey), with the warm-up loss (summed-pixel MSE of the glimpse). Every 100
# steps it prints the training reconstruction and two shares of the glimpses' chroma that the
# decoded glimpses reproduce (1 - sum|c - c_dec|^2 / sum|c|^2, with c = rgb - mean over channels):
# "glimpse" averages c over each glimpse first (the measure of hue.rs), "per-pixel" does not
# (0 for grey decodes, 1 for exact colours; background tints cannot mask grey squares).
#
# usage: dlp_hue_torch.py STEPS LR SCALE EPS INIT NORM PLACE
#   SCALE  glimpse side as a fraction of the image (0.5: the warm-up's first glimpses; 0.25)
#   EPS    Adam eps (the original's 1e-4)
#   INIT   small: every conv N(0, 0.01^2) as the original | final: the same but the decoder's
#          last conv at PyTorch's default | default: PyTorch's default everywhere
#   NORM   gn: GroupNorm(4) after each conv, convs without bias, as the original | none: biased
#          convs, no norm
#   PLACE  grid: glimpses at random patch centres | centred: on the squares (jitter <= 1.5 px)
import sys, math, torch, torch.nn as nn, torch.nn.functional as F

torch.manual_seed(0)
torch.set_num_threads(1)
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 500
lr = float(sys.argv[2]) if len(sys.argv) > 2 else 2e-4
scale = float(sys.argv[3]) if len(sys.argv) > 3 else 0.5
eps = float(sys.argv[4]) if len(sys.argv) > 4 else 1e-4
init = sys.argv[5] if len(sys.argv) > 5 else "small"
use_norm = (sys.argv[6] if len(sys.argv) > 6 else "gn") == "gn"
R, S, NF = 64, 16, 4

g = torch.Generator().manual_seed(1)
colors = torch.tensor([[230, 30, 30], [30, 200, 40], [40, 60, 230], [230, 220, 30]]) / 255.0
imgs = torch.full((256, 3, R, R), 200 / 255.0)
centres = torch.zeros(256, 4, 2)
for i in range(256):
    for j, col in enumerate(colors):
        y0 = int(torch.randint(4, R - 9, (1,), generator=g))
        x0 = int(torch.randint(4, R - 9, (1,), generator=g))
        imgs[i, :, y0:y0 + 5, x0:x0 + 5] = col[:, None, None]
        centres[i, j] = torch.tensor([y0 + 2.0, x0 + 2.0])
centred = (sys.argv[7] if len(sys.argv) > 7 else "grid") == "centred"


class ConvBlock(nn.Module):
    def __init__(s, ci, co, k, st, pad, up=False, norm=True):
        super().__init__()
        s.pad, s.up = pad, up
        s.conv = nn.Conv2d(ci, co, k, st, 0, bias=False)
        s.gn = nn.GroupNorm(4, co, eps=1e-4) if norm and use_norm else None
        if not use_norm:
            s.conv = nn.Conv2d(ci, co, k, st, 0, bias=True)

    def forward(s, x):
        x = F.pad(x, [s.pad] * 4, mode="replicate")
        x = s.conv(x)
        if s.gn is not None:
            x = s.gn(x)
        x = F.relu(x)
        if s.up:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        return x


class KeyPointCNN(nn.Module):
    def __init__(s, ch=(8, 16, 32), n_kp=16):
        super().__init__()
        layers = [ConvBlock(3, ch[0], 3, 1, 1), ConvBlock(ch[0], ch[0], 3, 1, 1)]
        prev = ch[0]
        for c in ch[1:]:
            layers += [ConvBlock(prev, c, 3, 2, 1), ConvBlock(c, c, 3, 1, 1)]
            prev = c
        s.body = nn.Sequential(*layers)
        s.keymap = nn.Conv2d(prev, n_kp, 1)

    def forward(s, x):
        return s.keymap(s.body(x))


class Enc(nn.Module):
    def __init__(s):
        super().__init__()
        s.cnn = KeyPointCNN()
        s.proj = nn.Linear(16 * 4 * 4, 64)
        s.mlp = nn.Sequential(nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, 64), nn.ReLU())
        s.head = nn.Linear(64, 2 * NF)

    def forward(s, x):
        h = s.mlp(s.proj(s.cnn(x).flatten(1)))
        return s.head(h).chunk(2, -1)


class Dec(nn.Module):
    def __init__(s):
        super().__init__()
        s.fc = nn.Sequential(nn.Linear(NF, 128), nn.ReLU(), nn.Linear(128, 16 * 64), nn.ReLU())
        s.up0 = ConvBlock(16, 32, 3, 1, 1, up=True)
        s.out = ConvBlock(32, 16, 3, 1, 1)
        s.final = nn.Conv2d(16, 4, 1)

    def forward(s, z):
        y = s.fc(z).view(-1, 16, 8, 8)
        return torch.sigmoid(s.final(s.out(s.up0(y))))


enc, dec = Enc(), Dec()
for m in list(enc.modules()) + list(dec.modules()):
    if init in ("small", "final") and isinstance(m, nn.Conv2d):
        nn.init.normal_(m.weight, 0, 0.01)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
if init == "final":
    nn.init.kaiming_uniform_(dec.final.weight, a=math.sqrt(5))
params = list(enc.parameters()) + list(dec.parameters())
opt = torch.optim.Adam(params, lr=lr, eps=eps)


def glimpses(x, ids):
    # 24 glimpses per image at random patch centres of the 8x8 grid, side `scale` of the image
    # (or, `centred`, on the squares' centres with a jitter of up to 1.5 px).
    b = x.shape[0]
    if centred:
        k = torch.randint(0, 4, (b, 24), generator=g)
        c = centres[ids][torch.arange(b)[:, None], k] + (torch.rand(b, 24, 2, generator=g) - 0.5) * 3
        py, px = c[..., 0] / 63 * 2 - 1, c[..., 1] / 63 * 2 - 1
    else:
        idx = torch.randint(0, 64, (b, 24), generator=g)
        py = ((idx // 8).float() * 8 + 3.5) / 63 * 2 - 1
        px = ((idx % 8).float() * 8 + 3.5) / 63 * 2 - 1
    theta = torch.zeros(b * 24, 2, 3)
    theta[:, 0, 0] = scale
    theta[:, 1, 1] = scale
    theta[:, 0, 2] = px.flatten()
    theta[:, 1, 2] = py.flatten()
    grid = F.affine_grid(theta, (b * 24, 3, S, S), align_corners=True)
    src = x.repeat_interleave(24, 0)
    return F.grid_sample(src, grid, align_corners=True)


def explained(gl, rgb):
    cv = lambda t: (t - t.mean(1, keepdim=True)).flatten(2).mean(2)
    cg, cd = cv(gl), cv(rgb)
    mean_measure = 1 - ((cg - cd) ** 2).sum().item() / (cg ** 2).sum().item()
    pg, pd = gl - gl.mean(1, keepdim=True), rgb - rgb.mean(1, keepdim=True)
    pixel_measure = 1 - ((pg - pd) ** 2).sum().item() / (pg ** 2).sum().item()
    return mean_measure, pixel_measure


probe = glimpses(imgs[:16], torch.arange(16))
for step in range(steps + 1):
    ids = torch.randint(0, 256, (16,), generator=g)
    gl = glimpses(imgs[ids], ids)
    mu, lv = enc(gl)
    z = mu + torch.randn_like(mu) * torch.exp(0.5 * lv)
    rgb = dec(z)[:, 1:]
    rec = ((gl - rgb) ** 2).flatten(1).sum(1).mean()
    kl = (-0.5 * (1 + lv - mu ** 2 - lv.exp())).sum(-1).mean() * 24
    loss = rec + 0.025 * 0.001 * kl
    opt.zero_grad()
    loss.backward()
    opt.step()
    if step % 100 == 0:
        with torch.no_grad():
            mu, _ = enc(probe)
            e, ep = explained(probe, dec(mu)[:, 1:])
        print(f"step {step}: rec {rec.item():.2f}, glimpse chroma explained {e:.3f}, per-pixel chroma explained {ep:.3f}", flush=True)
