"""Linear probe: is there translation signal in the untrained network's pooled head vectors?

Runs the untrained paper-default network (64 x 512) over 240 random pairs of simulated
sequences 00-03 (gaps 1-10), records the pooled vector v each pose head feeds its FC layers
(levels 3, 2, 1, 0), fits a ridge regression v -> t on 160 pairs and reports the held-out R^2
and correlation of the forward translation. Low numbers mean the pooled regression head has
no signal to start learning from.

    .venv/bin/python docs/training_runs/probes/linear_probe.py [WIDTH] [GAPS, e.g. 1,2,3]

Measured on 2026-12-13 (2-core CPU, about 30 s): held-out corr(tx) between -0.06 and 0.17 at
every level and every ridge weight (R^2 of tx negative throughout).
"""
import numpy as np, torch, sys
from regformer_ros.data.dataset import PairDataset, collate_pairs
from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import Augmentation, SensorConfig
from regformer_ros.train import run_model
torch.manual_seed(0); torch.set_num_threads(2)
if {"-h", "--help"} & set(sys.argv[1:]):
    print(__doc__)
    sys.exit(0)
W = int(sys.argv[1]) if len(sys.argv) > 1 else 512
gaps = [int(g) for g in sys.argv[2].split(",")] if len(sys.argv) > 2 else list(range(1, 11))
sensor = SensorConfig(height=64, width=W)
model = RegFormer(RegFormerConfig(sensor=sensor, dropout=0.0)).eval()
ds = PairDataset(".cache/sim_train", ["00","01","02","03"], gaps=gaps, augmentation=Augmentation(0,0,0), sensor=sensor, seed=0)
rng = np.random.default_rng(0)
vs = {k: [] for k in ["h3","h2","h1","h0"]}
def hook(name):
    def f(m, i, o): vs[name].append(i[0].detach().numpy())
    return f
model.head.fc.register_forward_hook(hook("h3"))
for j, r in enumerate(model.refine): r.head.fc.register_forward_hook(hook(f"h{2-j}"))
T = []
idx = rng.permutation(len(ds))[:240]
with torch.no_grad():
    for c in np.array_split(idx, 30):
        b = collate_pairs([ds[int(i)] for i in c]); run_model(model, b); T.append(b["t"].numpy())
T = np.concatenate(T)
for k, v in vs.items():
    X = np.concatenate(v); X = (X - X[:160].mean(0)) / (X[:160].std(0) + 1e-9)
    Xa = np.c_[X, np.ones(len(X))]
    for lam in [1.0, 10.0, 100.0]:
        A = Xa[:160]; w = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ T[:160])
        p = Xa[160:] @ w
        r2 = 1 - ((p - T[160:])**2).sum(0) / ((T[160:] - T[:160].mean(0))**2).sum(0)
        print(k, "lam", lam, "held-out R2 (tx,ty)", r2[:2].round(3), "corr tx", np.corrcoef(p[:,0], T[160:,0])[0,1].round(3))
