"""Probe: how well does a CNN recover the arm's pose entries (PROPRIO_POSE) from the front 64x64 image alone?

Trained on the front images of data/door_train80e5.h5, scored (R² per entry, then averaged) on every 2nd step of
data/door_eval.h5. Run from the repository root: `.venv/bin/python scripts/pose_probe.py 30`.
The same computation as the run logged in probe.log, reformatted for ruff. The image shifts are not seeded.
"""

import sys
import time

import h5py
import numpy as np
import torch
import torch.nn as nn

from viewimag.envs.tasks import PROPRIO_POSE

torch.set_num_threads(1)
torch.manual_seed(0)
keep = list(PROPRIO_POSE)


def load(path, episodes=None):
    X, Y = [], []
    with h5py.File(path, "r") as f:
        names = [n.decode() if isinstance(n, bytes) else n for n in f.attrs["viewpoint_names"]]
        vi = names.index("front")
        keys = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        for k in keys[:episodes]:
            X.append(f[k]["images"][:, vi])
            Y.append(f[k]["proprio"][:, keep])
    return np.concatenate(X), np.concatenate(Y)


def prep(X):
    return torch.from_numpy(X).permute(0, 3, 1, 2).float() / 255 - 0.5


Xtr, Ytr = load("data/door_train80e5.h5")
Xte, Yte = load("data/door_eval.h5")
Xte, Yte = Xte[::2], Yte[::2]
mu, sd = Ytr.mean(0), Ytr.std(0) + 1e-6
print("train", Xtr.shape, "test", Xte.shape, flush=True)
xtr, xte = prep(Xtr), prep(Xte)
ytr, yte = torch.from_numpy((Ytr - mu) / sd).float(), torch.from_numpy((Yte - mu) / sd).float()
net = nn.Sequential(nn.Conv2d(3, 32, 4, 2, 1), nn.ELU(), nn.Conv2d(32, 64, 4, 2, 1), nn.ELU(),
                    nn.Conv2d(64, 128, 4, 2, 1), nn.ELU(), nn.Conv2d(128, 256, 4, 2, 1), nn.ELU(),
                    nn.Flatten(), nn.Linear(256 * 16, 256), nn.ELU(), nn.Linear(256, len(keep)))
opt = torch.optim.Adam(net.parameters(), 1e-3)


def r2(x, y):
    with torch.no_grad():
        p = torch.cat([net(x[i:i + 256]) for i in range(0, len(x), 256)])
    return 1 - ((p - y) ** 2).mean(0) / y.var(0)


EPOCHS = int(sys.argv[1]) if len(sys.argv) > 1 else 30
t0 = time.time()
for ep in range(EPOCHS):
    perm = torch.randperm(len(xtr))
    for i in range(0, len(xtr), 64):
        b = perm[i:i + 64]
        dx, dy = np.random.randint(-2, 3, 2)  # shift by up to 2 px, so the net cannot memorise pixels
        xb = torch.roll(xtr[b], (int(dx), int(dy)), (2, 3))
        loss = ((net(xb) - ytr[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if ep % 5 == 4 or ep == EPOCHS - 1:
        a, h = r2(xtr[::4], ytr[::4]), r2(xte, yte)
        print(f"epoch {ep + 1} {time.time() - t0:.0f}s loss {loss.item():.3f} R2 train {a.mean():.3f} "
              f"held-out {h.mean():.3f} | joints(sin/cos) {h[:21].mean():.3f} eef pos {h[21:24].mean():.3f} "
              f"eef ori {h[24:32].mean():.3f} fingers {h[32:].mean():.3f}", flush=True)
