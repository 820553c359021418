"""pocketsphinx's US-English acoustic model, read and scored in numpy: MFCC features, senone log-likelihoods.

The aligner (``alignment.py``) needs, for every 10 ms frame, how well each of a few hundred context-dependent
HMM states (senones) explains the audio. pocketsphinx computes that one frame at a time in scalar C, which made
it most of a request's cost; here the same model is evaluated for a whole utterance at once with matrix
products: the front end gives the features pocketsphinx's own front end gives (``mfcc`` matches
``fe_process_utt`` to float precision with noise removal off), and the Gaussians of the phonetically tied
mixtures are scored as one ``[x², x] @ W`` product per feature stream.

The model files ship inside the ``pocketsphinx`` wheel; nothing here imports pocketsphinx's decoder.
File formats: sphinx3 binary ``means``/``variances``/``transition_matrices`` (an ``s3`` text header, a byte-order
word, then counts and float32 data), the binary model definition ``mdef`` (``BMDF``) and the 8-bit mixture-weight
dump ``sendump``.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

SAMPLE_RATE = 16000
FRAME_SHIFT = 160  # samples: 100 frames per second
FRAME_LENGTH = 410  # samples: pocketsphinx's default window of 25.625 ms
N_FFT = 512
N_FILTERS = 25  # the model's feat.params: -nfilt 25 -lowerf 130 -upperf 6800 -lifter 22
LOWER_HZ, UPPER_HZ = 130.0, 6800.0
N_CEPSTRA = 13
LIFTER = 22
PRE_EMPHASIS = 0.97
LOG_FLOOR = 1e-4  # power floor before the log; only digital silence reaches it
VARIANCE_FLOOR = 1e-4  # pocketsphinx's -varfloor
TRANSITION_FLOOR = 1e-4  # pocketsphinx's -tmatfloor
# sendump bytes are negated log weights in units of 2^10 steps of log base 1.0001 (SENSCR_SHIFT)
MIXW_UNIT = 1024 * np.log(1.0001)
WORD_POSITIONS = {"i": 0, "b": 1, "e": 2, "s": 3}  # internal, begin, end, single-phone word: the mdef's order


def model_dir() -> Path:
    """The en-us model folder inside the pocketsphinx wheel (found without importing pocketsphinx)."""
    import importlib.util

    spec = importlib.util.find_spec("pocketsphinx")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the pocketsphinx package (which carries the acoustic model) is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / "model" / "en-us"


# ---------------------------------------------------------------- front end


@cache
def _mel_filters() -> np.ndarray:
    """(N_FFT/2+1, N_FILTERS) triangles, equally spaced in mel, edges rounded to FFT bins, each of unit area."""
    mel = lambda f: 2595.0 * np.log10(1.0 + f / 700.0)  # noqa: E731
    hz = lambda m: 700.0 * (10.0 ** (m / 2595.0) - 1.0)  # noqa: E731
    bin_hz = SAMPLE_RATE / N_FFT
    low, step = mel(LOWER_HZ), (mel(UPPER_HZ) - mel(LOWER_HZ)) / (N_FILTERS + 1)
    freqs = np.arange(N_FFT // 2 + 1) * bin_hz
    out = np.zeros((len(freqs), N_FILTERS))
    for i in range(N_FILTERS):
        left, centre, right = (round(hz(low + step * (i + j)) / bin_hz) * bin_hz for j in range(3))
        rise = (freqs - left) / (centre - left)
        fall = (right - freqs) / (right - centre)
        out[:, i] = np.clip(np.minimum(rise, fall), 0.0, None) * (2.0 / (right - left))
    return out


@cache
def _cepstral_basis() -> np.ndarray:
    """(N_FILTERS, N_CEPSTRA): the orthonormal-scaled DCT-II of pocketsphinx's ``-transform dct`` with its lifter."""
    j = np.arange(N_FILTERS)
    k = np.arange(N_CEPSTRA)
    basis = np.cos(np.pi * k[None, :] * (j[:, None] + 0.5) / N_FILTERS) * np.sqrt(2.0 / N_FILTERS)
    basis[:, 0] = np.sqrt(1.0 / N_FILTERS)
    return basis * (1.0 + LIFTER / 2.0 * np.sin(np.pi * k / LIFTER))[None, :]


def n_frames(n_samples: int) -> int:
    """Frames pocketsphinx's front end makes of a whole utterance of ``n_samples``: every full window, then one
    more from the samples left over (zero-padded), which its end-of-utterance flush always adds."""
    return 1 if n_samples < FRAME_LENGTH else (n_samples - FRAME_LENGTH) // FRAME_SHIFT + 2


def _first_order(x: np.ndarray, keep: np.ndarray | float, start: np.ndarray) -> np.ndarray:
    """(frames, bands) y[t] = keep[t]·y[t-1] + (1 - keep[t])·x[t], y[-1] = ``start``, for all frames at once: a
    cumulative product and sum, in blocks short enough that the product stays far from underflow."""
    keep = np.broadcast_to(keep, x.shape)
    y = np.empty_like(x)
    prev = start
    for s in range(0, len(x), _TRACK_BLOCK):
        k = keep[s : s + _TRACK_BLOCK]
        gain = np.cumprod(k, axis=0)
        y[s : s + _TRACK_BLOCK] = gain * (prev + np.cumsum((1.0 - k) * x[s : s + _TRACK_BLOCK] / gain, axis=0))
        prev = y[min(s + _TRACK_BLOCK, len(x)) - 1]
    return y


def _track(x: np.ndarray, start: np.ndarray, rise: float = 0.005, fall: float = 0.5) -> np.ndarray:
    """(frames, bands) asymmetric tracker: y[t] = y[t-1] + r·(x[t] - y[t-1]), r = ``rise`` where x[t] >= y[t-1]
    and ``fall`` below; y[-1] = ``start``. The minimum-following noise and floor estimates of ``_suppress_noise``.

    For a given rise/fall pattern the recursion is linear (``_first_order``); the pattern is recomputed from the
    solution until it no longer changes, which then makes the solution exact. Speech settles in about a dozen
    rounds, each re-solving only from the first frame whose pattern changed; should a signal not settle, the
    frame-by-frame recursion finishes the job.
    """
    up = np.ones(x.shape, dtype=bool)
    up[0] = x[0] >= start
    y = np.empty_like(x)
    exact = 0  # frames before this are solved with their final pattern
    for _ in range(_TRACK_ROUNDS):
        first = exact - exact % _TRACK_BLOCK
        keep = np.where(up[first:], 1.0 - rise, 1.0 - fall)
        y[first:] = _first_order(x[first:], keep, start if first == 0 else y[first - 1])
        pattern = x[1:] >= y[:-1]
        changed = np.flatnonzero((pattern != up[1:]).any(axis=1))
        if not len(changed):
            return y
        exact = int(changed[0]) + 1
        up[1:] = pattern
    prev = start
    for t in range(len(x)):
        prev = np.where(x[t] >= prev, prev + rise * (x[t] - prev), prev + fall * (x[t] - prev))
        y[t] = prev
    return y


_TRACK_ROUNDS = 60
_TRACK_BLOCK = 512  # 0.5**512 keeps x / gain far below float64's overflow for any 16-bit power


def _decaying_max(x: np.ndarray, decay: float) -> np.ndarray:
    """y[t] = max(decay·y[t-1], x[t]) with y[-1] = 0, for positive x: a running maximum in the log domain."""
    n = len(x)
    y = np.empty_like(x)
    prev = np.full(x.shape[1], -np.inf)  # log of the carried peak
    step = np.log(decay)
    for s in range(0, n, _TRACK_BLOCK * 16):
        block = np.log(x[s : s + _TRACK_BLOCK * 16])
        k = np.arange(1, len(block) + 1)[:, None] * step
        running = np.maximum.accumulate(np.vstack([prev[None], block - k]), axis=0)[1:]
        y[s : s + len(block)] = np.exp(running + k)
        prev = running[-1] + k[-1]
    return y


def _band_average(x: np.ndarray, width: int = 9) -> np.ndarray:
    """Each band's mean over the ``width`` bands centred on it (fewer at the edges)."""
    half = width // 2
    padded = np.pad(np.cumsum(x, axis=1), ((0, 0), (half + 1, half)), mode="edge")
    padded[:, : half + 1] = 0.0
    sums = padded[:, width:] - padded[:, :-width]
    count = np.convolve(np.ones(x.shape[1]), np.ones(width), mode="same")
    return sums / count


def _suppress_noise(power: np.ndarray) -> np.ndarray:
    """pocketsphinx's ``-remove_noise`` (the model was trained on it), on (frames, bands) mel power.

    Per band: the power is smoothed (0.7/0.3), a noise estimate follows its minimum (fast down, slowly up) and is
    taken off; the remaining signal gets a floor that follows it the same way and a temporal mask behind its
    decaying peak (0.85 per frame); the frame is scaled by the gain signal/power (within 1/20..20), averaged
    over 9 neighbouring bands.
    """
    smooth = _first_order(power, 0.7, power[0])
    noise = _track(smooth, power[0] / 20.0)
    signal = np.maximum(smooth - noise, 1.0)
    floor = _track(signal, power[0] / 20.0)
    peak = np.vstack([np.zeros((1, power.shape[1])), _decaying_max(signal, 0.85)[:-1]]) * 0.85  # before frame t
    masked = np.maximum(np.where(signal < 0.85 * peak, 0.2 * peak, signal), floor)
    gains = np.maximum(np.where(masked < 20.0 * smooth, masked / smooth, 20.0), 1.0 / 20.0)
    return power * _band_average(gains)


def mfcc(samples: np.ndarray, *, remove_noise: bool = True) -> np.ndarray:
    """(frames, 13) cepstra of 16 kHz int16-scaled samples, as pocketsphinx's front end computes them."""
    x = np.asarray(samples, dtype=np.float64)
    n = n_frames(len(x))
    emphasised = np.zeros((n - 1) * FRAME_SHIFT + FRAME_LENGTH)
    if len(x):
        emphasised[0] = x[0]
        emphasised[1 : len(x)] = x[1:] - PRE_EMPHASIS * x[:-1]
    frames = np.lib.stride_tricks.sliding_window_view(emphasised, FRAME_LENGTH)[::FRAME_SHIFT][:n]
    power = np.abs(np.fft.rfft(frames * np.hamming(FRAME_LENGTH), N_FFT)) ** 2 @ _mel_filters()
    if remove_noise:
        power = _suppress_noise(power)
    return np.log(power + LOG_FLOOR) @ _cepstral_basis()


def features(cepstra: np.ndarray) -> np.ndarray:
    """(frames, 39) ``1s_c_d_dd`` features: batch-CMN cepstra, their deltas and double deltas.

    The cepstral mean is over the frames whose c0 is not negative (pocketsphinx leaves digital silence out of
    it). delta[t] = c[t+2] - c[t-2]; double delta[t] = delta[t+1] - delta[t-1]; the edges repeat the first and
    last frame, as pocketsphinx pads a whole utterance.
    """
    voiced = cepstra[:, 0] >= 0
    mean = cepstra[voiced].mean(axis=0) if voiced.any() else np.zeros(cepstra.shape[1])
    c = cepstra - mean
    p = np.concatenate([np.repeat(c[:1], 3, axis=0), c, np.repeat(c[-1:], 3, axis=0)])
    n = len(c)
    delta = p[5 : 5 + n] - p[1 : 1 + n]
    double = (p[6 : 6 + n] - p[2 : 2 + n]) - (p[4 : 4 + n] - p[:n])
    return np.concatenate([c, delta, double], axis=1)


# ---------------------------------------------------------------- model files


def _s3_body(path: Path) -> bytes:
    data = path.read_bytes()
    start = data.index(b"endhdr\n") + len(b"endhdr\n")
    if struct.unpack("<I", data[start : start + 4])[0] != 0x11223344:
        raise ValueError(f"{path.name}: not a little-endian sphinx3 file")
    return data[start + 4 :]


def _gaussians(path: Path) -> np.ndarray:
    """(codebooks, streams, densities, dims) float32 means or variances."""
    body = _s3_body(path)
    n_codebooks, n_streams, n_densities = struct.unpack("<3i", body[:12])
    dims = struct.unpack(f"<{n_streams}i", body[12 : 12 + 4 * n_streams])
    offset = 12 + 4 * n_streams + 4  # then the total count
    if len(set(dims)) != 1:
        raise ValueError(f"{path.name}: streams of unequal width are not supported")
    count = n_codebooks * n_streams * n_densities * dims[0]
    return np.frombuffer(body, "<f4", count, offset).reshape(n_codebooks, n_streams, n_densities, dims[0])


def _transitions(path: Path) -> np.ndarray:
    """(matrices, 3, 4) log probabilities: from each emitting state to itself, the next ones and the exit."""
    body = _s3_body(path)
    n, n_from, n_to, count = struct.unpack("<4i", body[:16])
    counts = np.frombuffer(body, "<f4", count, 16).reshape(n, n_from, n_to).astype(np.float64)
    probs = counts / counts.sum(axis=2, keepdims=True)
    allowed = counts > 0
    probs = np.where(allowed, np.maximum(probs, TRANSITION_FLOOR), 0.0)
    probs /= probs.sum(axis=2, keepdims=True)
    with np.errstate(divide="ignore"):
        return np.log(probs)


def _mixture_weights(path: Path, n_streams: int, n_densities: int, n_senones: int) -> np.ndarray:
    """(streams, densities, senones) natural-log mixture weights from the 8-bit ``sendump``."""
    data = path.read_bytes()
    offset = 0
    while True:  # length-prefixed header strings, ended by a zero length
        (length,) = struct.unpack("<i", data[offset : offset + 4])
        offset += 4 + length
        if length == 0:
            break
    rows, cols = struct.unpack("<2i", data[offset : offset + 8])
    if (rows, cols) != (n_densities, n_senones):
        raise ValueError(f"sendump holds {rows}×{cols} weights, the model {n_densities}×{n_senones}")
    raw = np.frombuffer(data, np.uint8, n_streams * rows * cols, offset + 8).reshape(n_streams, rows, cols)
    return -raw.astype(np.float32) * np.float32(MIXW_UNIT)


@dataclass(frozen=True, eq=False)
class ModelDefinition:
    """The binary mdef: CI phones, the triphone tree, and each phone's senones and transition matrix."""

    ciphones: list[str]
    silence: int  # CI id of SIL
    filler: np.ndarray  # (n_ci,) bool: SIL and the noise phones
    tree: np.ndarray  # cd_tree records (ctx, n_down, pid or first child)
    senones: np.ndarray  # (n_phone, 3) senone ids of each phone's states
    tmat: np.ndarray  # (n_phone,) transition matrix of each phone
    base: np.ndarray  # (n_phone,) CI phone of each phone (itself for a CI phone)
    n_senones: int

    @classmethod
    def read(cls, path: Path) -> ModelDefinition:
        data = path.read_bytes()
        if data[:4] != b"BMDF":
            raise ValueError(f"{path.name}: not a binary model definition")
        (text_len,) = struct.unpack("<i", data[8:12])
        o = 12 + text_len
        n_ci, n_phone, n_emit, _n_ci_sen, n_sen, _n_tmat, n_sseq, _n_ctx, n_tree, sil = struct.unpack(
            "<10i", data[o : o + 40]
        )
        o += 40
        names = []
        for _ in range(n_ci):
            end = data.index(b"\0", o)
            names.append(data[o:end].decode())
            o = end + 1
        o += (-o) % 4
        tree = np.frombuffer(data, np.dtype([("ctx", "<i2"), ("n_down", "<i2"), ("c", "<i4")]), n_tree, o)
        o += 8 * n_tree
        phones = np.frombuffer(data, np.dtype([("ssid", "<i4"), ("tmat", "<i4"), ("attr", "i1", 4)]), n_phone, o)
        o += 12 * n_phone + 4  # then the count of senone-sequence entries
        sseq = np.frombuffer(data, "<i2", n_sseq * n_emit, o).reshape(n_sseq, n_emit)
        return cls(
            names,
            sil,
            phones["attr"][:n_ci, 0] != 0,
            tree,
            sseq[phones["ssid"]].astype(np.int32),
            phones["tmat"].astype(np.int32),
            # a CD phone's attributes are (word position, ci, left, right)
            np.where(np.arange(n_phone) < n_ci, np.arange(n_phone), phones["attr"][:, 1]).astype(np.int32),
            n_sen,
        )

    def phone_id(self, ci: int, left: int, right: int, position: str) -> int:
        """The triphone of ``ci`` between ``left`` and ``right`` at a word ``position``, else -1."""
        ctx = (
            WORD_POSITIONS[position],
            ci,
            self.silence if self.filler[left] else left,
            self.silence if self.filler[right] else right,
        )
        base, count = 0, len(WORD_POSITIONS)
        for level in range(4):
            nodes = self.tree[base : base + count]
            hit = np.flatnonzero(nodes["ctx"] == ctx[level])
            if not len(hit):
                return -1
            node = nodes[hit[0]]
            if node["n_down"] == 0:
                return int(node["c"])
            base, count = int(node["c"]), int(node["n_down"])
        return -1

    @functools.lru_cache(maxsize=1 << 16)  # noqa: B019 - one model per process, its lookups are few and small
    def triphone(self, ci: int, left: int, right: int, position: str) -> int:
        """``phone_id``, backing off to the other word positions and then to the CI phone, as pocketsphinx does
        for a context the model never saw."""
        if self.filler[ci]:
            return ci
        for pos in (position, *(p for p in ("s", "b", "e", "i") if p != position)):
            found = self.phone_id(ci, left, right, pos)
            if found >= 0:
                return found
        return ci


class AcousticModel:
    """The en-us PTM model: 42 codebooks (one per CI phone) × 3 streams × 128 Gaussians, 5126 senones."""

    def __init__(self, folder: Path | None = None) -> None:
        folder = folder or model_dir() / "en-us"
        self.mdef = ModelDefinition.read(folder / "mdef")
        means = _gaussians(folder / "means").astype(np.float64)
        variances = np.maximum(_gaussians(folder / "variances").astype(np.float64), VARIANCE_FLOOR)
        self.n_codebooks, self.n_streams, self.n_densities, self.dims = means.shape
        precision = 1.0 / variances
        # log N(x) = -0.5 x²·p + x·(μp) + const, so one matrix product per stream scores every Gaussian
        const = -0.5 * (np.log(2 * np.pi * variances).sum(-1) + (means**2 * precision).sum(-1))
        # (streams, 2·dims+1, codebooks, densities): [x², x, 1] @ this is every Gaussian's log-density
        weights = np.concatenate([-0.5 * precision, means * precision, const[..., None]], axis=-1)
        self._scorer = np.ascontiguousarray(weights.transpose(1, 3, 0, 2)).astype(np.float32)
        self.log_mixw = _mixture_weights(folder / "sendump", self.n_streams, self.n_densities, self.mdef.n_senones)
        self.log_tmat = _transitions(folder / "transition_matrices")
        if self.mdef.senones.shape[1] != 3 or np.isfinite(self.log_tmat[:, 0, 2:]).any():
            raise ValueError(f"{folder}: the aligner needs three-state left-to-right phone HMMs without skips")
        # each senone's codebook is its CI phone's (phonetically tied mixtures)
        sen2cb = np.full(self.mdef.n_senones, -1, dtype=np.int32)
        sen2cb[self.mdef.senones.ravel()] = np.repeat(self.mdef.base, self.mdef.senones.shape[1])
        self.senone_codebook = sen2cb

    def ci_senones(self) -> np.ndarray:
        """The senones of every state of every context-independent phone: 42 phones × 3 states."""
        return self.mdef.senones[: len(self.mdef.ciphones)].ravel()

    def senone_scores(
        self, feats: np.ndarray, senones: np.ndarray, *, frames: np.ndarray | None = None, topn: int = 2
    ) -> np.ndarray:
        """(frames, len(senones)) log-likelihoods of ``feats`` (frames, 39) under each senone.

        A senone's score is, summed over the three streams, the log of its mixture over the ``topn`` best
        Gaussians of its codebook at that frame (pocketsphinx's -topn; the rest add next to nothing).
        ``frames``: (frames, len(senones)) bool, which scores are wanted; a codebook is evaluated only on the
        frames some wanted senone of it needs, and the scores not computed are -inf.
        """
        senones = np.asarray(senones, dtype=np.int64)
        n = len(feats)
        x = feats.reshape(n, self.n_streams, self.dims).astype(np.float32)
        stats = np.concatenate([x**2, x, np.ones((n, self.n_streams, 1), np.float32)], axis=-1)  # (T, s, 2·dims+1)
        codebook_of = self.senone_codebook[senones]
        books = np.unique(codebook_of)
        if frames is None:  # every frame of every codebook: one product per stream, all codebooks at once
            which = np.searchsorted(books, codebook_of)  # each senone's codebook among ``books``
            total = np.zeros((n, len(senones)), dtype=np.float32)
            for s in range(self.n_streams):
                g = stats[:, s] @ self._scorer[s][:, books].reshape(stats.shape[-1], -1)  # (T, books·k)
                total += self._mixtures(g.reshape(n, len(books), self.n_densities), s, which, senones, topn)
            return total
        # codebook by codebook, on the frames its wanted senones need; columns grouped by codebook meanwhile
        order = np.argsort(codebook_of, kind="stable")
        bounds = np.searchsorted(codebook_of[order], books, side="left").tolist() + [len(order)]
        wanted_grouped = frames[:, order]
        needed = np.logical_or.reduceat(wanted_grouped, bounds[:-1], axis=1)  # (T, books)
        grouped = np.full((n, len(senones)), -np.inf, dtype=np.float32)
        for start in range(0, n, _SCORE_BLOCK):  # time blocks: a long clip's words each need a few of them
            block = slice(start, min(n, start + _SCORE_BLOCK))
            for i, cb in enumerate(books.tolist()):
                rows = np.flatnonzero(needed[block, i]) + start
                if not len(rows):
                    continue
                a, b = bounds[i], bounds[i + 1]
                cols = np.flatnonzero(wanted_grouped[block, a:b].any(axis=0)) + a
                total = np.zeros((len(rows), len(cols)), dtype=np.float32)
                for s in range(self.n_streams):
                    g = stats[rows, s] @ self._scorer[s][:, cb]  # (rows, k)
                    total += self._mixture(g, self.log_mixw[s][:, senones[order[cols]]], topn)
                grouped[rows[:, None], cols[None, :]] = total
        if (order == np.arange(len(order))).all():  # the caller already grouped its senones by codebook
            return grouped
        out = np.empty_like(grouped)
        out[:, order] = grouped
        return out

    @staticmethod
    def _mixture(g: np.ndarray, log_w: np.ndarray, topn: int) -> np.ndarray:
        """``_mixtures`` for one codebook: (rows, k) log-densities ``g``, (k, senones) log weights ``log_w``."""
        rows = np.arange(len(g))
        total = None
        for k in range(topn):
            best = np.argmax(g, axis=1)
            term = g[rows, best][:, None] + np.take(log_w, best, axis=0)
            total = term if total is None else np.logaddexp(total, term)
            if k + 1 < topn:
                g[rows, best] = -np.inf
        return total

    def _mixtures(self, g: np.ndarray, stream: int, which: np.ndarray, senones: np.ndarray, topn: int) -> np.ndarray:
        """(rows, len(senones)) log mixtures over the ``topn`` best Gaussians, from ``g`` (rows, books, k): the
        log-densities of the books' Gaussians, senone j's in book ``which[j]`` (``g`` is overwritten: each best
        found is struck out before the next is looked for)."""
        log_w = self.log_mixw[stream]
        total = None
        for k in range(topn):
            best = np.argmax(g, axis=2)  # (rows, books)
            top = np.take_along_axis(g, best[:, :, None], axis=2)[:, :, 0]
            term = top[:, which] + log_w[best[:, which], senones[None, :]]
            total = term if total is None else np.logaddexp(total, term)
            if k + 1 < topn:
                np.put_along_axis(g, best[:, :, None], -np.inf, axis=2)
        return total


_SCORE_BLOCK = 200  # frames: the exact stage scores a codebook's senones block by block, where they are wanted


@cache
def default_model() -> AcousticModel:
    return AcousticModel()
