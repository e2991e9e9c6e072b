"""segment_baselines: statistical segmentation of demonstrations (thesis §5.1.1), scored against
the action-type boundaries, beside the learned segmentation.

The thesis ran BP-AR-HMM (figures 5.1-5.2). Here, from maintained libraries:
- `ar_hmm`: a sticky autoregressive HMM (dynamax's LinearAutoregressiveHMM, lag 1, 10 states,
  stickiness 10): a weak-limit stand-in for the beta-process AR-HMM. Fitted by EM (50 iterations,
  k-means start) on all the chosen demonstrations at once (joined end to end), segmented by Viterbi.
- `pelt`: change points of the signal's first difference (ruptures' PELT, l2 cost, BIC-style
  penalty 2 d log T): where the velocity changes.
Each runs on two signals: joints + gripper (7, like figure 5.1) and the end-effector pose alone
(7, like figure 5.2), standardized per channel. A boundary counts as found within +-k samples.
With `--policy DIR` the policy's segmentation and combined LSTMs (action types on the same
frames) are scored the same way.

Heavy libraries (dynamax, jax, ruptures) are the optional `segment` dependency group.
"""

import time
from pathlib import Path

import numpy as np

from hmlfd.cli import ArgumentParser, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.learning.action_types import ActionTypeConfig, action_types, transitions
from hmlfd.learning.demo_data import load_demonstrations
from hmlfd.learning.metrics import boundary_scores

SIGNALS = {"joints+gripper": ("joints", "gripper"), "pose": ("ee_pose",)}
AR_HMM_STATES, AR_HMM_STICKINESS, AR_HMM_ITERS = 10, 10.0, 50
AR_HMM_DITHERS = (0.05, 0.1, 0.2)


def _import(name):
    try:
        return __import__(name)
    except ImportError:
        raise HmlfdError(f"segment_baselines needs {name}: pip install -e '.[segment]'") from None


def standardized(demos, keys) -> list[np.ndarray]:
    """Zero mean, unit variance per channel over all demos; channels that never move (wrist 2
    stays at -pi/2 in our demonstrations) are left out, as they would make covariances singular."""
    signals = [np.concatenate([d.obs[k] for k in keys], axis=1) for d in demos]
    joined = np.concatenate(signals)
    moving = joined.std(0) > 1e-4
    mean, std = joined.mean(0)[moving], joined.std(0)[moving]
    return [(s[:, moving] - mean) / std for s in signals]


def ar_hmm_boundaries(signals: list[np.ndarray], seed: int = 0) -> list[list[int]]:
    """Viterbi state changes of one sticky AR-HMM fitted to all signals joined end to end."""
    _import("jax")
    import jax
    from dynamax.hidden_markov_model import LinearAutoregressiveHMM

    joined = np.concatenate(signals)
    hmm = LinearAutoregressiveHMM(AR_HMM_STATES, joined.shape[1], num_lags=1,
                                  transition_matrix_stickiness=AR_HMM_STICKINESS)
    # dynamax puts no prior on the emissions: where a channel holds still within a state (the
    # gripper while it holds a cup) the noise covariance turns singular and EM's likelihood NaN.
    # A little dither (standardized units) prevents it; more is tried only if that fails.
    for dither in AR_HMM_DITHERS:
        x = joined + dither * np.random.default_rng(seed).standard_normal(joined.shape)
        inputs = hmm.compute_inputs(x)
        params, props = hmm.initialize(key=jax.random.PRNGKey(seed), method="kmeans", emissions=x)
        params, log_probs = hmm.fit_em(params, props, x, inputs=inputs, num_iters=AR_HMM_ITERS, verbose=False)
        if np.isfinite(float(log_probs[-1])):
            break
    else:
        raise HmlfdError(f"the AR-HMM's EM diverged (log-likelihood NaN) even with dither {AR_HMM_DITHERS[-1]}")
    states = np.asarray(hmm.most_likely_states(params, x, inputs=inputs))
    out, start = [], 0
    for s in signals:
        own = states[start:start + len(s)]
        out.append([int(i) for i in np.flatnonzero(own[1:] != own[:-1]) + 1])
        start += len(s)
    return out


def pelt_boundaries(signals: list[np.ndarray]) -> list[list[int]]:
    """Change points of each signal's first difference (PELT, l2 cost)."""
    rpt = _import("ruptures")
    out = []
    for s in signals:
        velocity = np.diff(s, axis=0)
        velocity = velocity / np.maximum(velocity.std(0), 1e-9)
        penalty = 2 * velocity.shape[1] * np.log(len(velocity))
        ends = rpt.Pelt(model="l2", min_size=3).fit(velocity).predict(pen=penalty)
        out.append([int(e) + 1 for e in ends[:-1]])  # the last "end" is the signal's own end
    return out


def lstm_boundaries(policy_dir: Path, demos) -> dict:
    """Action-type changes predicted by the policy's combined LSTM and its segmentation LSTM."""
    from hmlfd.learning.bundle import load_bundle, load_comparison_models
    from hmlfd.learning.offline_evaluation import predict
    from hmlfd.learning.sequences import policy_inputs

    bundle = load_bundle(policy_dir)
    models = {"lstm_combined": bundle.controller, "lstm_segmentation": load_comparison_models(policy_dir)["segmentation"]}
    out = {name: [] for name in models}
    for d in demos:
        x = bundle.normalization.inputs(policy_inputs(bundle.config.recurrent, bundle.encoder, d.obs, d.rate_hz))
        for name, model in models.items():
            labels = predict(model, x)["action_type"].argmax(axis=1)
            out[name].append([i for i, _, _ in transitions(labels)])
    return out


def segment_baselines(paths, tolerance: int = 10, max_demos: int | None = None, policy_dir=None,
                      held_out_only: bool = False, action_config: ActionTypeConfig = ActionTypeConfig()) -> dict:
    demos = load_demonstrations(paths)
    if held_out_only:
        demos = [d for d in demos if d.valid]
    demos = demos[:max_demos] if max_demos else demos
    truth = [[i for i, _, _ in transitions(action_types(d.obs["gripper"], action_config))] for d in demos]
    results = {}
    methods = {"ar_hmm": ar_hmm_boundaries, "pelt": pelt_boundaries}
    for signal, keys in SIGNALS.items():
        signals = standardized(demos, keys)
        for method, find in methods.items():
            start = time.perf_counter()
            found = find(signals)
            results[f"{method}/{signal}"] = _score(truth, found, tolerance, time.perf_counter() - start)
    if policy_dir is not None:
        start = time.perf_counter()
        for name, found in lstm_boundaries(policy_dir, demos).items():
            results[f"{name}/features+state"] = _score(truth, found, tolerance, time.perf_counter() - start)
    return {"demos": [d.source for d in demos], "tolerance_steps": tolerance,
            "true_segments_per_demo": float(np.mean([len(t) + 1 for t in truth])), "methods": results}


def _score(truth, found, tolerance, seconds) -> dict:
    totals = {"matched": 0, "true": 0, "predicted": 0}
    for t, f in zip(truth, found):
        s = boundary_scores(t, f, tolerance)
        for k in totals:
            totals[k] += s[k]
    precision = totals["matched"] / totals["predicted"] if totals["predicted"] else 0.0
    recall = totals["matched"] / totals["true"] if totals["true"] else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1,
            "segments_per_demo": float(np.mean([len(f) + 1 for f in found])), "seconds": round(seconds, 2)}


def main(argv=None) -> int:
    p = ArgumentParser(prog="segment_baselines.py",
                       description="Statistical segmentation (sticky AR-HMM, PELT change points) of demonstrations on "
                       "joints+gripper and on the pose, scored against the action-type boundaries; with --policy also the "
                       "policy's LSTMs. Needs the optional 'segment' dependencies (pip install -e '.[segment]').",
                       epilog="Example: segment_baselines.py --data runs/demo/demos.h5 --policy runs/demo/policy --json")
    p.add_argument("--data", type=Path, action="append", required=True, help="demonstration file (repeatable)")
    p.add_argument("--policy", type=Path, help="policy bundle folder: score its LSTMs on the same frames")
    p.add_argument("--tolerance", type=positive_int, default=10, help="samples within which a boundary counts as found")
    p.add_argument("--max-demos", type=positive_int, help="use only the first N demonstrations")
    p.add_argument("--held-out", action="store_true", help="only the held-out demonstrations (those the policy never saw)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    args = p.parse_args(argv)
    result = segment_baselines(args.data, args.tolerance, args.max_demos, args.policy, args.held_out)
    print(f"{len(result['demos'])} demonstrations; action types give {result['true_segments_per_demo']:.1f} segments "
          f"per demonstration; boundaries within +-{args.tolerance} samples:")
    print(f"{'method/signal':34s} {'precision':>9s} {'recall':>7s} {'F1':>6s} {'segments':>9s}")
    for name, r in result["methods"].items():
        print(f"{name:34s} {r['precision']:9.2f} {r['recall']:7.2f} {r['f1']:6.2f} {r['segments_per_demo']:9.1f}")
    if args.json:
        print_json(result)
    return 0


def cli() -> None:
    run(main)
