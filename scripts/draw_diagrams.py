#!/usr/bin/env python3
"""Draw the record diagram (station, demonstrator, recorder, task monitor) and the station
inside it from diagram.GetGraphvizString() into diagrams/{record,station}_diagram.{dot,svg};
with --skills (the hierarchy) or --policy (the LSTM) also the closed-loop replay diagram, replay_diagram.{dot,svg}.
SVG needs Graphviz's `dot` (Debian package graphviz)."""
import shutil
import subprocess
import sys
from pathlib import Path

from hmlfd import DIAGRAMS_DIR
from hmlfd.cli import ArgumentParser, run
from hmlfd.errors import HmlfdError
from hmlfd.files import atomic_output, write_text_atomically
from hmlfd.recording.episode import build_record_diagram
from hmlfd.world.scenario import add_scenario_arguments, scenario_from_args


def main(argv=None):
    p = ArgumentParser(prog="draw_diagrams.py", description=__doc__)
    add_scenario_arguments(p)
    p.add_argument("--out-dir", type=Path, default=DIAGRAMS_DIR)
    p.add_argument("--depth", type=int, default=1, help="how many levels of subdiagrams to open (default 1)")
    p.add_argument("--policy", type=Path, help="policy bundle: also draw the LSTM's replay diagram")
    p.add_argument("--skills", type=Path, help="skill library (grasp skills, places.json): draw the hierarchical replay diagram")
    p.add_argument("--dot-optional", action="store_true",
                   help="without Graphviz, write the .dot files, warn, and succeed (the main job does this)")
    args = p.parse_args(argv)
    scenario = scenario_from_args(args)
    rd = build_record_diagram(scenario)
    pictures = {"record_diagram": rd.diagram.GetGraphvizString(max_depth=args.depth),
                "station_diagram": rd.station.GetGraphvizString(max_depth=1)}
    if args.policy or args.skills:
        from hmlfd.learning.bundle import load_bundle
        from hmlfd.replay.episode import build_replay_diagram

        replay = (build_replay_diagram(scenario, "hierarchical", skills=args.skills) if args.skills
                  else build_replay_diagram(scenario, "lstm", load_bundle(args.policy)))
        pictures["replay_diagram"] = replay.diagram.GetGraphvizString(max_depth=args.depth)
    have_dot = shutil.which("dot") is not None
    for name, dot_text in pictures.items():
        dot_path = args.out_dir / f"{name}.dot"
        write_text_atomically(dot_path, dot_text)
        print(dot_path)
        if have_dot:
            with atomic_output(args.out_dir / f"{name}.svg") as tmp:
                subprocess.run(["dot", "-Tsvg", str(dot_path), "-o", str(tmp)], check=True)
            print(args.out_dir / f"{name}.svg")
    if not have_dot:
        message = "Graphviz 'dot' not found (apt-get install graphviz); wrote only the .dot files"
        if not args.dot_optional:
            raise HmlfdError(message)
        print(f"draw_diagrams.py: warning: {message}", file=sys.stderr)

if __name__ == "__main__":
    run(main)
