#!/usr/bin/env python3
"""Fan-out throughput: piles and demonstrations with 1 and 2 workers on Ray (hmlfd/parallel.py),
against the multiprocessing pool hmlfd used before Ray (a copy of it below), in the same run,
and Ray's own cost per task.

Each engine runs the commands' own worker functions (generate_piles.py's pile, record_
demonstrations.py's episode) over the same seeds; 1 worker is the commands' in-process path.
`*_per_minute` is the throughput of ready workers (the pool started and every worker through its
initializer); `*_seconds` splits each run into start, run and stop, and `*_with_start` is the
ratio of whole runs, start-up included (Ray's start is a few seconds a command, whatever its size).
`joined_2` is 2 workers on a Ray that was already running (started once, as `ray start --head`
would, and joined by address as a command joins RAY_ADDRESS): what a user who runs many
commands pays.
`overhead_ms_per_task` is the wall time per task of a task that does nothing, run through the
same pool with 2 workers: what Ray adds to every pile or episode. `overhead_fraction_of_pile`
puts it against one pile's time (1 worker).

With `--repeats N` the three 2-worker engines run N times each, in turn (Ray, old pool, joined
Ray, Ray, ...), and every figure of theirs is the median over the N: one run of 8 piles on this
shared machine moves by 10-25 % from one run to the next, more than the engines differ.
`*_runs` keeps each run's seconds, and `*_ray_over_old_pool_2_each_turn` the ratio on ready
workers of each turn, whose two runs came one after the other.

Example: benchmarks/fanout.py --piles 8 --demos 4 --repeats 3 --json
"""

import argparse
import json
import multiprocessing
import signal
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

from hmlfd.grasping import generate
from hmlfd.grasping.piles import load_pile_scenario
from hmlfd.parallel import worker_pool
from hmlfd.recording import record
from hmlfd.world.scenario import load_scenario, scenario_to_yaml
from hmlfd import DEFAULT_SCENARIO


def _ignore_sigint_then(initializer, *initargs):
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    initializer(*initargs)


@contextmanager
def old_pool(workers: int, initializer, initargs=()):
    """hmlfd.parallel.worker_pool as it was before Ray (commit 749104f): a spawn-started Pool."""
    pool = multiprocessing.get_context("spawn").Pool(workers, _ignore_sigint_then, (initializer, *initargs))
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()


def _nothing(x):
    return x


def _ready():
    pass


def _hold(_):
    time.sleep(1.0)  # each worker takes one: when all return, every worker has run its initializer


def run(engine: str, workers: int, initializer, initargs, task, seeds) -> dict:
    """Seconds to start the pool (until every worker has run its initializer), to run task(seed)
    over the seeds on the ready pool, and to close it."""
    start = time.perf_counter()
    if workers == 1:
        initializer(*initargs)
        ready = time.perf_counter()
        results = [task(seed) for seed in seeds]
        done = closed = time.perf_counter()
    else:
        if engine == "old":
            pool = old_pool(workers, initializer, initargs)
        else:  # "ray": a private local Ray; otherwise the address of a running one to join
            pool = worker_pool(workers, initializer, initargs, address=None if engine == "ray" else engine)
        with pool as pool:
            list(pool.imap(_hold, range(workers)))
            ready = time.perf_counter() - 1.0  # the hold is not start-up
            results = list(pool.imap(task, seeds))
            done = time.perf_counter()
        closed = time.perf_counter()
    assert len(results) == len(seeds)
    held = 1.0 if workers > 1 else 0.0
    return {"start_s": ready - start, "run_s": done - ready - held, "stop_s": closed - done,
            "total_s": closed - start - held}


def overhead_ms(tasks: int) -> float:
    with worker_pool(2, _ready, ()) as pool:  # the pool's start is not a per-task cost
        list(pool.imap(_nothing, range(10)))
        start = time.perf_counter()
        list(pool.imap(_nothing, range(tasks)))
        return 1000.0 * (time.perf_counter() - start) / tasks


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--piles", type=int, default=8, help="piles per measurement (default 8)")
    p.add_argument("--demos", type=int, default=4, help="demonstration episodes per measurement (default 4)")
    p.add_argument("--pile-scenario", type=Path, default=generate.DEFAULT_PILE_SCENARIO,
                   help="pile scenario (default diagrams/piles.yaml)")
    p.add_argument("--object", default="nut", help="pile object (default nut)")
    p.add_argument("--repeats", type=int, default=1,
                   help="runs of each 2-worker engine, in turn; their medians are reported (default 1)")
    p.add_argument("--quick", action="store_true", help="a first look: 2 piles and 2 episodes")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args(argv)
    if args.quick:
        args.piles, args.demos = 2, 2
    if args.piles < 1 or args.demos < 1 or args.repeats < 1:
        p.error("--piles, --demos and --repeats must be positive")
    load_pile_scenario(args.pile_scenario)  # a bad scenario fails here, not in a worker
    work = {
        "piles": (generate._init_worker, (str(args.pile_scenario), args.object), generate._worker_pile,
                  list(range(80000, 80000 + args.piles))),
        "demos": (record._init_worker, (scenario_to_yaml(load_scenario(DEFAULT_SCENARIO)),), record._worker_episode,
                  list(range(0, args.demos))),
    }
    out = {"piles": args.piles, "demos": args.demos, "repeats": args.repeats, "cpus": multiprocessing.cpu_count()}
    measure_all(work, out, args.repeats)
    if args.json:
        print(json.dumps(out, sort_keys=True))


def joined(initializer, initargs, task, seeds) -> dict:
    """run() on a Ray started beforehand, as `ray start --head` would start it, and joined by
    address as a command joins RAY_ADDRESS; its own start is not the command's."""
    from ray.cluster_utils import Cluster

    running_ray = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
    try:
        return run(running_ray.address, 2, initializer, initargs, task, seeds)
    finally:
        running_ray.shutdown()


def median_times(runs: list[dict]) -> dict:
    return {key: statistics.median(r[key] for r in runs) for key in runs[0]}


def measure_all(work, out, repeats: int = 1):
    for kind, (initializer, initargs, task, seeds) in work.items():
        runs = {"2": [], "old_pool_2": [], "joined_2": []}
        for _ in range(repeats):  # in turn, so that a slow spell of the machine falls on every engine
            runs["2"].append(run("ray", 2, initializer, initargs, task, seeds))
            runs["old_pool_2"].append(run("old", 2, initializer, initargs, task, seeds))
            runs["joined_2"].append(joined(initializer, initargs, task, seeds))
        times = {"1": run("ray", 1, initializer, initargs, task, seeds),
                 **{engine: median_times(r) for engine, r in runs.items()}}
        out[f"{kind}_runs"] = {engine: [round(t["total_s"], 2) for t in r] for engine, r in runs.items()}
        # each turn's own ratio on ready workers: the two engines ran one after the other in it
        out[f"{kind}_ray_over_old_pool_2_each_turn"] = [
            round(old["run_s"] / ray["run_s"], 3) for ray, old in zip(runs["2"], runs["old_pool_2"])]
        rate = {k: round(60.0 * len(seeds) / t["run_s"], 3) for k, t in times.items()}
        out[f"{kind}_per_minute"] = {"1": rate["1"], "2": rate["2"]}
        out[f"{kind}_per_minute_old_pool"] = {"2": rate["old_pool_2"]}
        out[f"{kind}_ray_over_old_pool_2"] = round(rate["2"] / rate["old_pool_2"], 3)
        out[f"{kind}_seconds"] = {k: {key: round(v, 2) for key, v in t.items()} for k, t in times.items()}
        out[f"{kind}_ray_over_old_pool_2_with_start"] = round(times["old_pool_2"]["total_s"] / times["2"]["total_s"], 3)
        out[f"{kind}_joined_ray_over_old_pool_2_with_start"] = round(
            times["old_pool_2"]["total_s"] / times["joined_2"]["total_s"], 3)
        print(f"{kind}, on ready workers: 1 worker {rate['1']}/min, 2 on Ray {rate['2']}/min, 2 on the old pool "
              f"{rate['old_pool_2']}/min (Ray / old: {out[f'{kind}_ray_over_old_pool_2']}); start + stop: Ray "
              f"{times['2']['start_s'] + times['2']['stop_s']:.1f} s, old pool "
              f"{times['old_pool_2']['start_s'] + times['old_pool_2']['stop_s']:.1f} s; with them, Ray / old: "
              f"{out[f'{kind}_ray_over_old_pool_2_with_start']}; joining a running Ray (start + stop "
              f"{times['joined_2']['start_s'] + times['joined_2']['stop_s']:.1f} s): "
              f"{out[f'{kind}_joined_ray_over_old_pool_2_with_start']}", flush=True)
    out["overhead_ms_per_task"] = round(overhead_ms(200), 2)
    pile_ms = 60000.0 / out["piles_per_minute"]["1"]  # one pile on one worker
    out["overhead_fraction_of_pile"] = round(out["overhead_ms_per_task"] / pile_ms, 5)
    print(f"Ray's cost per task: {out['overhead_ms_per_task']} ms, {100 * out['overhead_fraction_of_pile']:.2f} % "
          f"of a pile ({pile_ms:.0f} ms)")


if __name__ == "__main__":
    main()
