"""Learnability probe: does a short training run make the translation depend on the input?

Trains a reduced-resolution RegFormer (64 x 512) for STEPS steps of batch 4 on simulated
KITTI-layout data (mixed gaps 1-10, no augmentation, dropout 0), then prints the validation
RTE next to the RTE of the constant mean predictor, and the correlation and spread of the
predicted forward translation. A collapsed run predicts one constant translation (spread 0.00).

    bash scripts/make_synthetic_dataset.sh
    .venv/bin/python docs/training_runs/probes/learnability_probe.py base 150          # paper defaults
    .venv/bin/python docs/training_runs/probes/learnability_probe.py k16 150           # authors' 16-NN gathering
    .venv/bin/python docs/training_runs/probes/learnability_probe.py xs0.5_ts10 150    # xyz_scale 0.5, t x10
    .venv/bin/python docs/training_runs/probes/learnability_probe.py wd0 150           # no Adam L2 weight decay
    .venv/bin/python docs/training_runs/probes/learnability_probe.py bn 150            # BatchNorm on the pooled vector
    .venv/bin/python docs/training_runs/probes/learnability_probe.py bnmlp 150         # BatchNorm in the gathering MLP
    .venv/bin/python docs/training_runs/probes/learnability_probe.py lr1e-4 150        # Adam lr 1e-4
    .venv/bin/python docs/training_runs/probes/learnability_probe.py proc_rc 150       # Procrustes solver + corr. loss
    .venv/bin/python docs/training_runs/probes/learnability_probe.py g12_proc_rc 150   # same, gaps 1-2 only
    .venv/bin/python docs/training_runs/probes/learnability_probe.py g12 150           # paper head, gaps 1-2 only
    .venv/bin/python docs/training_runs/probes/learnability_probe.py proc_rc_crop80 150  # 80 m crop, not 50 m
    .venv/bin/python docs/training_runs/probes/learnability_probe.py proc_rc_nodist 150  # no distance penalty
    (a third argument, an integer, changes the seed of the initialisation and the batches)

Measured on 2026-12-13 (2-core CPU, 150 steps each, about 90 s): base, k16, ts10, xs0.5 and wd0
all collapse (std tx 0.00 m, val RTE 3.37 m = the mean predictor); bn escapes the collapse in
training mode (std tx 2.32 m, corr 0.24) but its running statistics blow up in eval (RTE 100 m;
with batch statistics of the 24 validation pairs RTE 3.31 m, corr 0.23; after a precise-BN
recalibration RTE 3.47 m, corr 0.05); bnmlp (BatchNorm inside the gathering MLP) still
collapses (std tx 0.00 m, RTE 3.40 m), and so does lr1e-4 (std tx 0.00 m, RTE 3.37 m).
Variants since removed from this script: an ActNorm (data-initialised affine) on the pooled
vector collapsed (std tx 0.01 m), as did adding a soft-correspondence displacement to the motion embedding (disp: std tx 0.00 m) and
an auxiliary correspondence loss on it (disp_corr: std 0.01 m, corr 0.21). Even gaps 1-2 only
collapse with the paper's head (g12: std tx 0.00 m, RTE 0.57 m vs 0.52 m mean predictor).
`docs/training_runs/probes/linear_probe.py`, a ridge regression from the pooled head vectors of the untrained
network, finds no forward-translation signal (held-out corr <= 0.17 at every level): the pooled regression has nothing to start from.
What escapes is the Procrustes solver with the correspondence loss (pose_solver="procrustes",
corr_loss_weight=1): proc_rc reaches RTE 3.12 m (corr 0.44, std tx 0.56 m) at gaps 1-10 and
g12_proc_rc RTE 0.46 m against 0.52 m (corr 0.75) at gaps 1-2, within the same 150 steps.
"""
import sys
import time

import numpy as np
import torch

from regformer_ros.data.dataset import PairDataset, collate_pairs
from regformer_ros.model.loss import RegFormerLoss
from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import Augmentation, SensorConfig
from regformer_ros.train import run_model


def main(variant: str = "base", steps: int = 150, seed: int = 0,
         root: str = ".cache/sim_train") -> None:
    torch.manual_seed(seed)
    # crop80: the projection's horizontal crop (SensorConfig.max_range) at 80 m, not 50 m
    sensor = SensorConfig(height=64, width=512, max_range=80.0 if "crop80" in variant else 50.0)
    kw = dict(sensor=sensor, dropout=0.0)
    if "k16" in variant:
        kw["gather_k"] = 16
    if "proc" in variant:
        kw["pose_solver"] = "procrustes"
    if "xs" in variant:
        kw["xyz_scale"] = float(variant.split("xs")[1].split("_")[0])
    model = RegFormer(RegFormerConfig(**kw))
    if "nodist" in variant:   # the coarse matching without its learned distance penalty
        model.gather.match_dist_scale.data.zero_()
        model.gather.match_dist_scale.requires_grad_(False)
    tscale = float(variant.split("ts")[1]) if "ts" in variant else 1.0
    if tscale != 1.0:
        for head in [model.head] + [r.head for r in model.refine]:
            head.fc_t.register_forward_hook(lambda m, i, o: o * tscale)
    if "bn" in variant and "bnmlp" not in variant:  # batch-normalise the pooled motion vector before the FCs
        for head in [model.head] + [r.head for r in model.refine]:
            head.fc = torch.nn.Sequential(torch.nn.BatchNorm1d(head.fc[0].in_features), *head.fc)
    if "bnmlp" in variant:  # BatchNorm inside the gathering MLP (as the authors' conv+BN MLPs)
        class NormAct(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.norms = torch.nn.ModuleDict()
                self.act = torch.nn.GELU()

            def forward(self, h):
                key = str(h.shape[-1])
                if key not in self.norms:
                    self.norms[key] = torch.nn.BatchNorm1d(h.shape[-1]).to(h.device)
                return self.act(self.norms[key](h.reshape(-1, h.shape[-1])).view(h.shape))
        model.gather.act = NormAct()
        model.gather.act(torch.zeros(2, model.gather.fc1.out_features))
        model.gather.act(torch.zeros(2, model.gather.fc2.out_features))
    loss_fn = RegFormerLoss(corr_weight=1.0 if "rc" in variant else 0.0)
    wd = 0.0 if "wd0" in variant else 1e-4
    lr = float(variant.split("lr")[1].split("_")[0]) if "lr" in variant else 1e-3
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=lr,
                           weight_decay=wd)
    noaug = Augmentation(0, 0, 0)
    gaps = [1, 2] if "g12" in variant else list(range(1, 11))
    ds = PairDataset(root, [f"{i:02d}" for i in range(8)], gaps=gaps,
                     augmentation=noaug, sensor=sensor, seed=0)
    val = PairDataset(root, ["16"], gaps=[1, 2] if "g12" in variant else [1, 5, 10],
                     augmentation=noaug, sensor=sensor, seed=1)
    vb = collate_pairs([val[int(i)] for i in np.linspace(0, len(val) - 1, 24).astype(int)])
    rng = np.random.default_rng(seed)
    t0 = time.time()
    for it in range(steps):
        b = collate_pairs([ds[int(i)] for i in rng.integers(0, len(ds), 4)])
        out = run_model(model.train(), b)
        loss, st = loss_fn(out.quats, out.trans, b["q"], b["t"], out.matches)
        if it % 25 == 0:
            print(it, {k: round(v, 3) for k, v in st.items()}, flush=True)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        opt.step()
    with torch.no_grad():
        out = run_model(model.eval(), vb)
        if "bn" in variant:
            report(variant + " eval/running-stats", out, vb, t0, steps)
            out_tr = run_model(model.train(), vb)
            report(variant + " train-mode batch stats (24)", out_tr, vb, t0, steps)
            for m in model.modules():  # precise BN: population statistics of the final weights
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.reset_running_stats()
                    m.momentum = None
            for _ in range(25):
                run_model(model.train(), collate_pairs([ds[int(i)] for i in rng.integers(0, len(ds), 4)]))
            out = run_model(model.eval(), vb)
            variant += " precise-BN"
    report(variant, out, vb, t0, steps)


def report(variant, out, vb, t0, steps):
    t, tg = out.trans[-1].numpy(), vb["t"].numpy()
    err = np.linalg.norm(t - tg, axis=1)
    mean_err = np.linalg.norm(tg - tg.mean(0), axis=1)
    print(f"{variant}: {steps} steps in {time.time() - t0:.0f} s; val RTE {err.mean():.2f} m "
          f"(mean predictor {mean_err.mean():.2f} m); corr(tx, tx_gt) "
          f"{np.corrcoef(t[:, 0], tg[:, 0])[0, 1]:.3f}; std tx {t[:, 0].std():.2f} m "
          f"(ground truth {tg[:, 0].std():.2f} m)")


if __name__ == "__main__":
    if {"-h", "--help"} & set(sys.argv[1:]):
        print(__doc__)
        sys.exit(0)
    main(sys.argv[1] if len(sys.argv) > 1 else "base", int(sys.argv[2]) if len(sys.argv) > 2 else 150,
         int(sys.argv[3]) if len(sys.argv) > 3 else 0)
