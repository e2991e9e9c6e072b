"""plot_grasp_curve: a grasp skill's executed success against the number of piles it was
trained on, with the baselines of each run beside it, from evaluate_grasping.py's JSON files.

Each --result is one evaluate_grasping.py --out (or --json) file. A file written before the JSON
said how many piles the skill trained on (`skill_train_piles`) takes it as PILES=FILE; results
of one recipe share a line, named SERIES: before them (SERIES:PILES=FILE), default "gpn".
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hmlfd.cli import ArgumentParser, print_json, run  # noqa: E402
from hmlfd.errors import HmlfdError  # noqa: E402
from hmlfd.files import atomic_output  # noqa: E402

METHODS = ("gpn", "random_image", "random_object", "oracle")
STYLE = {"gpn": ("tab:blue", "o", "-"), "random_image": ("tab:orange", "s", ":"),
         "random_object": ("tab:green", "^", ":"), "oracle": ("tab:gray", "D", "--")}


def read_point(spec: str) -> dict:
    """One point of the curve from '[SERIES:][PILES=]FILE'."""
    series, _, rest = spec.partition(":") if ":" in spec.split("=")[0] else ("gpn", "", spec)
    piles, _, name = rest.rpartition("=") if "=" in rest else ("", "", rest)
    path = Path(name)
    try:
        result = json.loads(path.read_text())
    except FileNotFoundError:
        raise HmlfdError(f"--result {path}: no such file") from None
    except OSError as e:  # a folder, no permission
        raise HmlfdError(f"--result {path}: {e.strerror or e}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise HmlfdError(f"--result {path} is not JSON ({e})") from None
    if not isinstance(result, dict) or "methods" not in result or "n" not in result:
        raise HmlfdError(f"--result {path} is not an evaluate_grasping.py result")
    if "gpn" not in result["methods"]:
        raise HmlfdError(f"--result {path} has no gpn method: nothing to put on the curve")
    if result.get("complete") is False:
        raise HmlfdError(f"--result {path} is an unfinished run ({result['n']} piles); finish it with --resume")
    if piles:
        if not piles.isdigit() or int(piles) < 1:
            raise HmlfdError(f"--result {spec}: PILES must be a positive whole number")
        train_piles = int(piles)
    elif result.get("skill_train_piles"):
        train_piles = int(result["skill_train_piles"])
    else:
        raise HmlfdError(f"--result {path} does not say how many piles its skill trained on: give it as PILES={path}")
    return {"file": str(path), "series": series or "gpn", "object": result.get("object"), "train_piles": train_piles,
            "n": int(result["n"]),
            **{m: result["methods"][m]["successes"] for m in METHODS if m in result["methods"]}}


def plot_curve(points: list, out: Path, title: str) -> Path:
    points = sorted(points, key=lambda p: p["train_piles"])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    x = sorted({p["train_piles"] for p in points})
    series = list(dict.fromkeys(p["series"] for p in points))
    for k, name in enumerate(series):
        mine = [p for p in points if p["series"] == name]
        colour = STYLE["gpn"][0] if k == 0 else plt.cm.tab10(4 + k)
        ax.plot([p["train_piles"] for p in mine], [100 * p["gpn"] / p["n"] for p in mine], color=colour, marker="o",
                linestyle="-", label=name, zorder=3)  # above the baselines: a skill as good as the oracle stays seen
        for p in mine:
            ax.annotate(f"{p['gpn']}/{p['n']}", (p["train_piles"], 100 * p["gpn"] / p["n"]), textcoords="offset points",
                        xytext=(6, -12 if k == 0 else 6), fontsize=8, color=colour)
    for m in METHODS[1:]:
        have = sorted({(p["train_piles"], 100 * p[m] / p["n"]) for p in points if m in p})
        if have:
            colour, marker, line = STYLE[m]
            ax.plot(*zip(*have), color=colour, marker=marker, linestyle=line, label=f"{m} (the same piles)")
    ax.set_xscale("log")
    ax.set_xticks(x, [str(v) for v in x])
    ax.minorticks_off()
    ax.set_xlabel("training piles")
    ax.set_ylabel("executed grasps that lift (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic_output(Path(out)) as tmp:
        fig.savefig(tmp, dpi=110, format=Path(out).suffix.lstrip(".") or "png")
    plt.close(fig)
    return Path(out)


def main(argv=None) -> int:
    p = ArgumentParser(prog="plot_grasp_curve.py", description=__doc__.split("\n\n")[0].replace("plot_grasp_curve: ", ""),
                       epilog="Example: plot_grasp_curve.py --result 144=nut_20.json --result nut_50.json "
                       "--out nut_curve.png")
    p.add_argument("--result", action="append", required=True, metavar="[SERIES:][PILES=]FILE",
                   help="an evaluate_grasping.py result (repeatable); PILES= when the file does not say how many "
                   "piles its skill trained on; SERIES: names the recipe's line (default gpn)")
    p.add_argument("--out", type=Path, required=True, help="figure to write (.png or .svg)")
    p.add_argument("--title", default="", help="the figure's title (default: the object)")
    p.add_argument("--json", action="store_true", help="print the curve's points as one JSON line")
    args = p.parse_args(argv)
    points = [read_point(spec) for spec in args.result]
    objects = {pt["object"] for pt in points}
    if len(objects) > 1:
        raise HmlfdError(f"the results are of different objects ({', '.join(sorted(map(str, objects)))}): one curve each")
    title = args.title or f"{objects.pop()} grasp skill: executed success against training piles"
    plot_curve(points, args.out, title)
    print(f"{len(points)} points -> {args.out}")
    if args.json:
        print_json({"points": points, "figure": str(args.out)})
    return 0


def cli() -> None:
    run(main)
