"""regformer_ros.data.recipes: the v4 training data's recipe, one home for its seeds."""
import argparse
from pathlib import Path

from regformer_ros.cli import simulate
from regformer_ros.data.recipes import main, randomized_dataset

REPO = Path(__file__).resolve().parents[1]


def test_the_recipe_lines_are_simulate_commands_and_the_script_reads_them(capsys):
    rows = randomized_dataset()
    assert [r.split for r in rows].count("train") == 32 and len(rows) == 40
    assert len({r.seed for r in rows}) == len(rows)            # no seed used twice
    assert main(["TR", "TE"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(rows)
    p = argparse.ArgumentParser()
    simulate.add_arguments(p)
    for r, line in zip(rows, lines):
        root, seq, seed, frames, *rest = line.split()
        a = p.parse_args([root, "--seq", f"{int(seq):02d}", "--seed", seed, "--frames", frames,
                          *rest])
        assert (a.out_root == "TE") == (r.split == "test")
        assert (int(a.seq), a.seed, a.frames, a.scene, a.randomize) == (
            r.seq, r.seed, r.frames, r.scene, r.randomize)
    # the dataset script takes its jobs from here, not from a list of its own
    script = (REPO / "scripts" / "make_randomized_dataset.sh").read_text()
    assert "regformer_ros.data.recipes" in script and "1100" not in script
