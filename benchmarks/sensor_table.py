#!/usr/bin/env python3
"""The sensor table (README, "Accuracy"; docs/sensors/README.md): for each sensor, what is
detected with no parameter, and how the pipeline and the network alone register it (the paper's
pair protocol, ``regformer eval`` with its defaults and ``--sensor auto``).

Per input ROOT:SEQ (a KITTI-layout sequence with reference poses): the detection line of
``regformer eval`` (the first scan, nothing given), then at gap 1 the pipeline's translation
error against the reference (mean over verified pairs, and the share within 3 cm: rejected
pairs count as outside) and at gap 5 the pipeline's RR (a rejected pair is a failure) and the
network alone's RR (its level-0 estimate). Writes OUT.json and a markdown table OUT.md.

    .venv/bin/python benchmarks/sensor_table.py --out docs/sensors/table \\
        --input "real HDL-32E drive=.cache/real/hdl32e:00" \\
        --input "sim VLP-16 8101=.cache/sim_sensors22:01"
"""
import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from regformer_ros.geometry import invert_transform  # noqa: E402


def evaluate(root, seq, gap, stride, extra):
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "regformer_ros.cli.main", "eval", "--kitti", root,
               "--seqs", seq, "--gap", str(gap), "--stride", str(stride), "--out", tmp,
               "--save-pairs", f"{tmp}/pairs.npz", "--no-progress", *extra]
        run = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        if run.returncode:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{run.stderr[-3000:]}")
        res = json.loads(Path(tmp, "eval.json").read_text())
        pairs = dict(np.load(f"{tmp}/pairs.npz"))
    detected = next((line.split(": ", 1)[1] for line in run.stderr.splitlines()
                     if line.startswith("sensor detected")), "not detected")
    return res, pairs, detected


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--input", action="append", required=True, metavar="NAME=ROOT:SEQ")
    p.add_argument("--stride5", type=int, default=1, help="stride of the gap-5 pairs")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("eval_args", nargs="*", help="more `regformer eval` arguments (after --)")
    args = p.parse_args()
    rows = []
    for item in args.input:
        name, _, where = item.partition("=")
        root, _, seq = where.rpartition(":")
        r1, p1, detected = evaluate(root, seq, 1, 1, args.eval_args)
        r5, _, _ = evaluate(root, seq, 5, args.stride5, args.eval_args)
        err = np.array([np.linalg.norm((invert_transform(g) @ e)[:3, 3])
                        for e, g in zip(p1["T_est"], p1["T_gt"])])
        ok = p1["accepted"].astype(bool)
        fin1 = r1["overall"]["levels"]["final"]
        fin5, net5 = r5["overall"]["levels"]["final"], r5["overall"]["levels"]["0"]
        row = {"input": name, "root": root, "seq": seq, "detected": detected,
               "gap1_pairs": int(len(err)), "gap1_rejected": int((~ok).sum()),
               "gap1_rte_mean_m": float(err[ok].mean()) if ok.any() else None,
               "gap1_within_3cm": float(((err < 0.03) & ok).mean()),
               "gap5_pairs": fin5["pairs"], "gap5_pipeline_rr": fin5["rr"],
               "gap5_rejected": fin5.get("rejected"), "gap5_network_rr": net5["rr"],
               "gap5_network_rte_mean_m": net5["rte_mean"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps(rows, indent=2))
    lines = ["| input | detected with no parameter | gap 1: pipeline mean RTE (within 3 cm) "
             "| gap 5: pipeline RR (rejected) | gap 5: network alone RR |",
             "|---|---|---|---|---|"]
    for r in rows:
        det = r["detected"].split(":")[0]
        rte = (f"{100 * r['gap1_rte_mean_m']:.1f} cm" if r["gap1_rte_mean_m"] is not None
               else "-")
        lines.append(f"| {r['input']} | {det} | {rte} ({100 * r['gap1_within_3cm']:.0f} % of "
                     f"{r['gap1_pairs']}) | {100 * r['gap5_pipeline_rr']:.1f} % of "
                     f"{r['gap5_pairs']} ({r['gap5_rejected']}) | "
                     f"{100 * r['gap5_network_rr']:.1f} % |")
    Path(f"{args.out}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
