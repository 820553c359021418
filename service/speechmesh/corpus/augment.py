"""Augmentation of synthetic speech so it sounds less like a clean engine and more like a recording.

Order: mild reverberation (a synthetic room), then additive noise at a signal-to-noise ratio of 10-40 dB, then a
gain. The SNR is the ratio of the mean power of the (reverberated) speech over the whole clip to the mean power of
the noise, so it is exactly what the returned ``snr_db`` says. The gain never clips: when the drawn gain would push
the peak past ``PEAK_LIMIT`` it is lowered, and the gain actually applied is reported. Lengths are kept, so word
and phone timings of the clean audio hold for the augmented one.
"""

from __future__ import annotations

import math

import numpy as np

SNR_RANGE_DB: tuple[float, float] = (10.0, 40.0)
GAIN_RANGE_DB: tuple[float, float] = (-12.0, 6.0)
RT60_RANGE_S: tuple[float, float] = (0.15, 0.5)  # a small, furnished room; longer smears the lips' timing
DRR_RANGE_DB: tuple[float, float] = (6.0, 15.0)  # direct sound stays dominant: "mild"
NOISE_PROB = 0.85
REVERB_PROB = 0.5
NOISE_COLOURS: dict[str, float] = {"white": 0.0, "pink": 1.0, "brown": 2.0}  # power spectrum ~ 1 / f**exponent
PEAK_LIMIT = 0.99


def coloured_noise(n: int, colour: str, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples of unit-power noise whose power spectrum falls as 1 / f**exponent (see NOISE_COLOURS)."""
    if colour not in NOISE_COLOURS:
        raise ValueError(f"unknown noise colour {colour!r}; use one of {', '.join(NOISE_COLOURS)}")
    white = rng.standard_normal(n)
    exponent = NOISE_COLOURS[colour]
    if exponent:
        spectrum = np.fft.rfft(white)
        freqs = np.arange(len(spectrum), dtype=np.float64)
        freqs[0] = 1.0  # keep DC finite; it is removed below
        spectrum /= freqs ** (exponent / 2.0)
        white = np.fft.irfft(spectrum, n)
    white = white - white.mean()
    power = float(np.mean(white**2))
    return white / math.sqrt(power) if power > 0 else white


def room_impulse_response(sr: int, rt60: float, drr_db: float, rng: np.random.Generator) -> np.ndarray:
    """A synthetic impulse response: a unit direct path, then exponentially decaying noise that falls 60 dB in
    ``rt60`` seconds, scaled so the direct-to-reverberant energy ratio is ``drr_db``."""
    n = max(2, int(round(rt60 * sr)))
    t = np.arange(1, n) / sr
    tail = rng.standard_normal(n - 1) * np.exp(-3.0 * math.log(10.0) * t / rt60)  # 60 dB of amplitude decay
    tail *= math.sqrt(10.0 ** (-drr_db / 10.0) / float(np.sum(tail**2)))
    return np.concatenate([[1.0], tail])


def reverberate(samples: np.ndarray, ir: np.ndarray) -> np.ndarray:
    """Convolve with an impulse response, keeping the input's length (the tail past the end is cut)."""
    from scipy.signal import fftconvolve  # seconds to import: only synthesis needs it, not the command line

    return fftconvolve(np.asarray(samples, dtype=np.float64), ir)[: len(samples)]


def add_noise(samples: np.ndarray, snr_db: float, noise: np.ndarray) -> np.ndarray:
    """``samples`` plus ``noise`` scaled so that mean signal power / mean noise power is ``snr_db``."""
    signal_power = float(np.mean(np.asarray(samples, dtype=np.float64) ** 2))
    noise_power = float(np.mean(noise**2))
    if signal_power <= 0 or noise_power <= 0:
        return np.asarray(samples, dtype=np.float64).copy()
    scale = math.sqrt(signal_power / (noise_power * 10.0 ** (snr_db / 10.0)))
    return samples + scale * noise


def augment(samples: np.ndarray, sr: int, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Randomly reverberate, add noise (10-40 dB SNR) and change the gain; returns (float32 samples, params).

    params: ``reverb`` (None or {"rt60_s", "drr_db", "seed"}), ``noise`` (None or {"colour", "snr_db", "seed"}) and
    ``gain_db`` (as applied). The seeds rebuild the impulse response and the noise (``room_impulse_response``,
    ``coloured_noise``). The same rng state gives the same result.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0:
        raise ValueError(f"augment needs a non-empty 1-D array of samples, got shape {x.shape}")
    params: dict = {"reverb": None, "noise": None}
    # Every draw happens whatever is enabled, so one choice does not shift the random stream of the others.
    use_reverb, use_noise = rng.random() < REVERB_PROB, rng.random() < NOISE_PROB
    rt60, drr = rng.uniform(*RT60_RANGE_S), rng.uniform(*DRR_RANGE_DB)
    snr = rng.uniform(*SNR_RANGE_DB)
    colour = list(NOISE_COLOURS)[int(rng.integers(len(NOISE_COLOURS)))]
    gain_db = rng.uniform(*GAIN_RANGE_DB)
    ir_seed, noise_seed = (int(s) for s in rng.integers(0, 2**63, size=2))
    if use_reverb:
        x = reverberate(x, room_impulse_response(sr, rt60, drr, np.random.default_rng(ir_seed)))
        params["reverb"] = {"rt60_s": float(rt60), "drr_db": float(drr), "seed": ir_seed}
    if use_noise:
        x = add_noise(x, snr, coloured_noise(len(x), colour, np.random.default_rng(noise_seed)))
        params["noise"] = {"colour": colour, "snr_db": float(snr), "seed": noise_seed}
    peak = float(np.max(np.abs(x)))
    gain = 10.0 ** (gain_db / 20.0)
    if peak * gain > PEAK_LIMIT:
        gain = PEAK_LIMIT / peak
    params["gain_db"] = float(20.0 * math.log10(gain)) if gain > 0 else 0.0
    return (x * gain).astype(np.float32), params
