#!/usr/bin/env python3
"""Regenerate config/registration_node.yaml from regformer_ros.ros.node_config.PARAMETERS (the
one list of the node's parameters), and the README's parameter table between its two
``<!-- parameters -->`` markers. Run after adding or changing a parameter; tests check both.

    .venv/bin/python scripts/write_node_config.py
"""
import json
import textwrap
from pathlib import Path

from regformer_ros.ros.node_config import LIVE_PARAMETERS, PARAMETERS

MARK = "<!-- parameters -->"

HEADER = """# registration_node parameters: every parameter with its default.
# Use: ros2 run regformer_ros registration_node --ros-args --params-file <this file>
# '/**' applies to the node under any name or namespace.
# Generated from regformer_ros/ros/node_config.py PARAMETERS by scripts/write_node_config.py.
/**:
  ros__parameters:
"""


def _float(x) -> str:
    r = repr(float(x))
    mant, e, exp = r.partition("e")
    return f"{mant}.0e{exp}" if e and "." not in mant else r  # YAML 1.1 needs the dot


def _value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_float(x) for x in v) + "]"
    return _float(v) if isinstance(v, float) else repr(v)


def render() -> str:
    out = [HEADER]
    for name, (default, meaning) in PARAMETERS.items():
        out.extend(textwrap.wrap(meaning, 94, initial_indent="    # ", subsequent_indent="    # "))
        out.append(f"    {name}: {_value(default)}\n")
    out.append("    # use_sim_time (standard ROS parameter): true when replaying a bag with --clock\n"
               "    use_sim_time: false\n")
    return "\n".join(line.rstrip("\n") for line in out) + "\n"


def _readme_default(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v or '""'
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def readme_table() -> str:
    """The README's parameter table (live = ``ros2 param set`` applies it while running)."""
    rows = ["| name | default | live | meaning |", "|---|---|---|---|"]
    for name, (default, meaning) in PARAMETERS.items():
        live = "live" if name in LIVE_PARAMETERS else "read-only"
        rows.append(f"| `{name}` | `{_readme_default(default)}` | {live} | {meaning} |")
    rows.append("| `use_sim_time` | `false` | read-only | standard ROS parameter |")
    return "\n".join(rows)


def update_readme(text: str) -> str:
    head, mark, rest = text.partition(MARK)
    _, mark2, tail = rest.partition(MARK)
    if not mark or not mark2:
        raise SystemExit(f"README.md needs two {MARK} markers around the parameter table")
    return f"{head}{MARK}\n{readme_table()}\n{MARK}{tail}"


if __name__ == "__main__":
    root = Path(__file__).resolve().parents[1]
    path = root / "config" / "registration_node.yaml"
    path.write_text(render())
    print(f"wrote {path}")
    readme = root / "README.md"
    readme.write_text(update_readme(readme.read_text()))
    print(f"wrote the parameter table of {readme}")
