"""DART-style perturbation of the teacher's command (Laskey et al. 2017): a smooth random signal
per joint, drawn from the episode's seed, that the recorded demonstrations are driven with
(demonstrator.command_noise) while their labels stay the teacher's clean plan."""

import functools

import numpy as np

NOISE_FREQUENCIES = (0.15, 0.6)  # Hz, range of the perturbation's sinusoids (3 per joint)


def perturbation(seed: int, t: float) -> np.ndarray:
    """(6,) a smooth random signal of unit std per joint: three sinusoids each, with
    frequencies and phases drawn from `seed`. A function of time, so it needs no state."""
    f, phase = _perturbation_waves(seed)
    return np.sqrt(2 / 3) * np.sin(2 * np.pi * f * t + phase).sum(axis=1)


@functools.lru_cache(maxsize=64)
def _perturbation_waves(seed: int):
    """(frequencies, phases), each (6, 3), of `seed`'s perturbation: drawn once, not at every
    evaluation of the arm's command (every physics step)."""
    rng = np.random.default_rng([seed, 2])
    return rng.uniform(*NOISE_FREQUENCIES, (6, 3)), rng.uniform(0, 2 * np.pi, (6, 3))
