#!/usr/bin/env python3
"""Policy training and inference speed on this machine, per preset:
- encoder training samples per second (one Adam step on a batch of stereo pairs + depth targets);
- LSTM training samples (time steps) per second (full sequences of 300 steps, 4 per batch);
- ms per 10 Hz control step at replay: the encoder on one stereo pair, then one LSTM step with
  its carried state.
Weights are random (speed depends only on the preset); inputs are random images of the
recorded size. Measure on otherwise idle cores: torch threads slow down badly on busy ones."""

import argparse
import json
import time

import torch

from hmlfd.learning.encoder import ENCODER_PRESETS, StereoDepthEncoder, depth_targets, rmse_loss
from hmlfd.learning.recurrent import RecurrentConfig, RecurrentPolicy, sequence_loss
from hmlfd.learning.recipe import RECIPES

PRESET_RECIPES = {"default": RECIPES["vision"], "thesis": RECIPES["thesis"]}


def _timed(step, repeats: int) -> float:
    step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    return (time.perf_counter() - t0) / repeats


def measure(preset: str, repeats: int) -> dict:
    cfg, schedule = ENCODER_PRESETS[preset], PRESET_RECIPES[preset]
    torch.manual_seed(0)
    encoder = StereoDepthEncoder(cfg)
    batch = schedule.encoder_batch
    stereo = torch.randint(0, 256, (batch, 2, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
    target = depth_targets(torch.rand(batch, cfg.image_size, cfg.image_size, 1).numpy() * 2, cfg)
    optimizer = torch.optim.Adam(encoder.parameters(), lr=1e-4)

    def encoder_step():
        optimizer.zero_grad()
        rmse_loss(encoder(stereo), target).backward()
        optimizer.step()

    encoder.train()
    encoder_s = _timed(encoder_step, repeats)
    lstm = RecurrentPolicy(RecurrentConfig(mode="combined"))
    sequences, steps = schedule.sequence_batch, 300
    x = torch.randn(sequences, steps, lstm.cfg.input_dim)
    targets = {"action": torch.randn(sequences, steps, 7), "action_type": torch.randint(0, 3, (sequences, steps)),
               "mask": torch.ones(sequences, steps)}
    lstm_optimizer = torch.optim.Adam(lstm.parameters(), lr=1e-3)

    def lstm_step():
        lstm_optimizer.zero_grad()
        sequence_loss(lstm, lstm(x)[0], targets).backward()
        lstm_optimizer.step()

    lstm.train()
    lstm_s = _timed(lstm_step, repeats)
    encoder.eval()
    lstm.eval()
    one = stereo[:1]
    state = [None]

    def control_step():
        with torch.no_grad():
            features = encoder.features(one[:, 0], one[:, 1])
            _, state[0] = lstm(torch.cat([features, torch.zeros(1, lstm.cfg.input_dim - features.shape[1])], 1)[:, None],
                               state[0])

    step_s = _timed(control_step, 5 * repeats)
    return {"samples_per_s": batch / encoder_s, "encoder_samples_per_s": batch / encoder_s,
            "lstm_samples_per_s": sequences * steps / lstm_s, "step_ms": 1e3 * step_s,
            "parameters": sum(p.numel() for p in encoder.parameters()) + sum(p.numel() for p in lstm.parameters())}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=sorted(PRESET_RECIPES), choices=sorted(PRESET_RECIPES))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="one repeat of the default preset (a test runs it)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args()
    if args.quick:
        args.presets, args.repeats = ["default"], 1
    torch.set_num_threads(2)
    results = {name: measure(name, args.repeats) for name in args.presets}
    for name, r in results.items():
        print(f"{name:8s} encoder {r['encoder_samples_per_s']:8.1f} samples/s, LSTM {r['lstm_samples_per_s']:9.0f} "
              f"steps/s, control step {r['step_ms']:6.2f} ms ({r['parameters'] / 1e6:.1f} M parameters)")
    if "default" in results and "thesis" in results:
        print(f"thesis / default training time per sample: "
              f"{results['default']['encoder_samples_per_s'] / results['thesis']['encoder_samples_per_s']:.1f}x")
    if args.json:
        print(json.dumps({"presets": results}, sort_keys=True))


if __name__ == "__main__":
    main()
