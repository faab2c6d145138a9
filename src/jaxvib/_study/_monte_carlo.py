"""`monte_carlo` and `sweep`: chunked, vmapped, sharded, resumable Monte Carlo studies."""

import dataclasses
import itertools
import sys
import time
from typing import Any

import equinox as eqx
import jax
import numpy as np

from .._checks import UNSET, renamed
from .._solution import RESULTS, code, code_names
from ._prepare import (
    Point,
    layout,
    prepare,
    simulate_all,
    traced_noise,
    wishart_supported,
    with_level,
)
from ._settings import Study
from ._store import ChunkStore, settings_hash
from ._summary import summarise
from ._trials import METHODS, Runner

FORMAT = "jaxvib-study-1"
_CODE_NAMES = code_names()


class MonteCarloResult(eqx.Module):
    """Per-trial results and summary of [`jaxvib.monte_carlo`][] (numpy arrays, host side).

    **Fields:**

    - `eigenvalues`: (trials, 2n) identified eigenvalues, sorted like
      `StructuralModel.eigenvalues()`; `true_eigenvalues`: (2n,).
    - `estimates`: {name: (trials, ...)} identified matrices (`M, C, K`, or
      `MinvK, MinvC, D1` for `StateSpace`: the identifier's `truth`/`estimates` keys);
      `truth`: the true ones.
    - `errors`: {name: (trials,)} relative Frobenius errors of each matrix.
    - `result`: (trials,) `RESULTS` codes as integers (0 = successful; names via
      `result_names`); `rank`, `condition_number`: (trials,) regressor diagnostics.
    - `summary`: statistics over the successful trials (see `jaxvib.monte_carlo`).
    - `method` (also `sampler`): the sampling path used (`"wishart"`, `"explicit"`,
      `"gram"`); `settings`: the grid point (for sweeps);
      `complete`: False when `max_chunks` stopped the study early.
    - `stats`: how it ran: `compile_seconds` (compiling the trial program, zero when this
      process had compiled it already), `run_seconds` (the trials, after compilation),
      `trials_per_second` (of the run), `devices`, `processes`, `block` (trials per
      program call and device), `chunk_size`, `programs_compiled`, `chunks_loaded`.
    """

    eigenvalues: np.ndarray
    true_eigenvalues: np.ndarray
    estimates: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]
    errors: dict[str, np.ndarray]
    result: np.ndarray
    rank: np.ndarray
    condition_number: np.ndarray
    summary: dict[str, Any]
    method: str = eqx.field(static=True)
    settings: dict[str, Any] = eqx.field(static=True)
    complete: bool = eqx.field(static=True)
    stats: dict[str, Any] = eqx.field(static=True)

    @property
    def trials(self) -> int:
        return int(self.result.shape[0])

    @property
    def sampler(self) -> str:
        """The sampling path used (the `sampler=` of `monte_carlo`; same as `method`)."""
        return self.method

    @property
    def successful(self) -> np.ndarray:
        """(trials,) True where the trial's result code is `successful`."""
        return self.result == int(code(RESULTS.successful))

    def result_names(self) -> list[str]:
        """The result code of each trial by name (e.g. `'successful'`, `'rank_deficient'`)."""
        return [_CODE_NAMES[int(c)] for c in self.result]


class Sweep(eqx.Module):
    """Results of [`jaxvib.sweep`][]: one [`jaxvib.MonteCarloResult`][] per grid point.

    `points[i]` is a dict of the grid coordinates of `results[i]` (`noise_level`,
    `sampling_interval`, `record_length`, `excitation` index), in row-major order of the
    axes given.
    """

    points: tuple[dict[str, Any], ...] = eqx.field(static=True)
    results: tuple[MonteCarloResult, ...]
    axes: dict[str, tuple] = eqx.field(static=True)

    def __len__(self) -> int:
        return len(self.results)


class _Progress:
    def __init__(self, total: int, enabled: bool, desc: str):
        self.enabled, self.total, self.desc, self.done = enabled, total, desc, 0
        self.seconds = 0.0
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=total, unit="trial", desc=desc, file=sys.stderr)

    def compiling(self, devices: int) -> None:
        if self.enabled and self.bar is None:
            print(
                f"\r{self.desc}: compiling the trial program for {devices} device(s)...",
                end="",
                file=sys.stderr,
                flush=True,
            )

    def update(self, n: int, seconds: float, compile_seconds: float = 0.0) -> None:
        self.done += n
        self.seconds += seconds
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(f"compile {compile_seconds:.1f} s", refresh=False)
            self.bar.update(n)
            return
        rate = self.done / self.seconds if self.seconds > 0 else float("inf")
        print(
            f"\r{self.desc}: {self.done}/{self.total} trials, {rate:,.0f} trials/s "
            f"(compile {compile_seconds:.1f} s, run {self.seconds:.1f} s)",
            end="",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            print(file=sys.stderr)


def _resolve_method(method: str, study: Study, point: Point) -> str:
    if method == "auto":
        return "wishart" if point.compressed is not None else "explicit"
    if method not in METHODS:
        raise ValueError(f"`sampler` must be 'auto' or one of {METHODS}, got {method!r}.")
    if method == "wishart" and point.compressed is None:
        why = wishart_supported(study, point.records)
        raise ValueError(
            f"sampler='wishart' is not exact here ({why}); use sampler='explicit' or 'auto'."
        )
    return method


def _default_block(point: Point, method: str) -> int:
    """Trials per program call and device: a power of two, ~16 MiB of work arrays, never
    a function of the number of trials (so any study of these settings, and its warm-up,
    runs the same compiled program)."""
    if method == "wishart":
        q = sum(c.R.shape[0] for c in point.compressed)
        per_trial = 8 * q * q * 8
    else:
        cells = sum(r.m * sum(w for _, w in layout(r)) for r in point.records)
        per_trial = cells * 8 * 6
    block = (16 << 20) // per_trial
    return int(np.clip(1 << max(int(block).bit_length() - 1, 0), 8, 512))


def _flatten(out: dict) -> dict:
    flat = {k: np.asarray(out[k]) for k in ("eigenvalues", "result", "rank", "condition_number")}
    for nm, v in out["errors"].items():
        flat[f"error__{nm}"] = np.asarray(v)
    for nm, v in out["estimates"].items():
        flat[f"estimate__{nm}"] = np.asarray(v)
    return flat


def _chunk_spec(point: Point) -> dict:
    """The keys of a stored chunk (`_flatten`) and the shape of one trial's entry."""
    spec = {"eigenvalues": np.shape(point.true_eigenvalues)}
    spec.update({k: () for k in ("result", "rank", "condition_number")})
    for nm, v in point.truth.items():
        spec[f"error__{nm}"] = ()
        spec[f"estimate__{nm}"] = np.shape(v)
    return spec


def _run_point(
    study,
    point,
    *,
    trials,
    key,
    chunk_size,
    devices,
    path,
    progress,
    method,
    max_chunks,
    settings,
    desc,
) -> MonteCarloResult:
    if not isinstance(trials, int | np.integer) or trials < 1:
        raise ValueError(f"`trials` must be a positive integer, got {trials!r}.")
    if not (isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)):
        raise TypeError("`key` must be a typed JAX key: `jax.random.key(seed)`.")
    method = _resolve_method(method, study, point)
    devices = list(jax.devices() if devices is None else devices)
    ndev = len(devices)
    if ndev < 1:
        raise ValueError("`devices` must hold at least one device.")
    nproc = len({d.process_index for d in devices})
    per_proc = {d.process_index for d in devices}
    counts = [sum(d.process_index == p for d in devices) for p in per_proc]
    if len(set(counts)) > 1:
        raise ValueError(
            f"`devices` must hold the same number of devices of every process, got {counts}."
        )
    block = _default_block(point, method)
    if chunk_size is None:
        chunk_size = ndev * block * 8
    elif not isinstance(chunk_size, int | np.integer) or chunk_size < 1:
        raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size!r}.")
    else:
        # Blocks no longer than a device's share of a chunk (a power of two: few programs).
        share = -(-int(chunk_size) // ndev)
        block = min(block, 1 << (share - 1).bit_length())
    n_chunks = -(-trials // chunk_size)
    lead = jax.process_index() == min(per_proc)
    store = None
    if path is not None:
        digest = settings_hash(
            eqx.filter(point, eqx.is_array),
            key,
            str(eqx.filter(point, eqx.is_array, inverse=True)),
            np.asarray([trials, chunk_size]),
            method.encode(),
            FORMAT.encode(),
        )
        store = ChunkStore(
            path,
            digest,
            {
                "trials": trials,
                "chunk_size": chunk_size,
                "method": method,
                "settings": {k: str(v) for k, v in settings.items()},
                "format": FORMAT,
            },
            spec=_chunk_spec(point),
            write=lead,
        )
    if method == "wishart":
        # The exact sampler reads sigma from `compressed`; dropping the noise model (a static
        # part of the compiled program) lets e.g. noise on x, v, a and noise on f share one
        # compilation.
        point = dataclasses.replace(point, noise=None)
    runner = Runner(point, method, key, block, devices)
    bar = _Progress(trials, progress, desc)
    parts, computed, loaded, run_seconds, done = [], 0, 0, 0.0, 0
    try:
        for c in range(n_chunks):
            start, stop = c * chunk_size, min(trials, (c + 1) * chunk_size)
            flat = None if store is None else _load(store, c, nproc, start, stop)
            if flat is None:
                if max_chunks is not None and computed >= max_chunks:
                    break
                if computed == 0:
                    bar.compiling(len(runner.local))
                    runner.compile()
                t0 = time.perf_counter()
                flat = _flatten(runner.run(start, stop - start))
                computed += 1
                if store is not None and lead:
                    store.save(c, flat, start, stop)
                seconds = time.perf_counter() - t0
                run_seconds += seconds
                done += stop - start
                bar.update(stop - start, seconds, runner.compile_seconds)
            else:
                loaded += 1
                bar.update(stop - start, 0.0, runner.compile_seconds)
            parts.append(flat)
    finally:
        bar.close()
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else None
    if cat is None:
        raise ValueError("`max_chunks=0` computed nothing and no chunks were on disk.")
    stats = {
        "compile_seconds": runner.compile_seconds,
        "run_seconds": run_seconds,
        "trials_per_second": done / run_seconds if run_seconds > 0 else float("nan"),
        "devices": ndev,
        "processes": nproc,
        "block": runner.block,
        "chunk_size": int(chunk_size),
        "programs_compiled": runner.compiled,
        "chunks_loaded": loaded,
    }
    return _result(point, cat, method, settings, complete=len(parts) == n_chunks, stats=stats)


def _load(store: ChunkStore, c: int, nproc: int, start: int, stop: int):
    """Chunk c from disk; with several processes the lead process decides (every process
    must compute the same chunks) and the folder must be shared by all of them."""
    flat = store.load(c, start, stop)
    if nproc == 1:
        return flat
    from jax.experimental import multihost_utils

    have = bool(multihost_utils.broadcast_one_to_all(np.asarray(flat is not None)))
    if have and flat is None:
        raise ValueError(
            f"chunk {c} of `path={str(store.path)!r}` is on the lead process's disk but not "
            "on this one's: with several processes `path` must be a shared filesystem."
        )
    return flat if have else None


def _result(point: Point, cat: dict, method, settings, complete, stats) -> MonteCarloResult:
    names = tuple(point.truth)
    errors = {nm: cat[f"error__{nm}"] for nm in names}
    estimates = {nm: cat[f"estimate__{nm}"] for nm in names}
    truth = {nm: np.asarray(v) for nm, v in point.truth.items()}
    lam0 = np.asarray(point.true_eigenvalues)
    ok = cat["result"] == int(code(RESULTS.successful))
    codes, counts = np.unique(cat["result"], return_counts=True)
    tally = {_CODE_NAMES[int(c)]: int(k) for c, k in zip(codes, counts, strict=True)}
    summary = summarise(cat["eigenvalues"], lam0, errors, estimates, truth, ok, tally)
    return MonteCarloResult(
        eigenvalues=cat["eigenvalues"],
        true_eigenvalues=lam0,
        estimates=estimates,
        truth=truth,
        errors=errors,
        result=cat["result"],
        rank=cat["rank"],
        condition_number=cat["condition_number"],
        summary=summary,
        method=method,
        settings=dict(settings),
        complete=complete,
        stats=stats,
    )


def monte_carlo(
    study: Study,
    *,
    trials: int,
    key: jax.Array,
    chunk_size: int | None = None,
    devices=None,
    path=None,
    progress: bool = True,
    sampler: str = UNSET,
    max_chunks: int | None = None,
    method: str = UNSET,
    bound: bool = False,
) -> MonteCarloResult:
    r"""Run `trials` independent noisy identifications of one [`jaxvib.Study`][].

    The noise-free record is simulated once; trial i draws its noise from
    `jax.random.fold_in(key, i)`, so results do not depend on the chunk size or the number
    of devices. Each trial is `identify(noisy_record, identifier, throw=False)`: a failed
    trial (rank deficient, too few samples, ...) is a result code, never an exception.
    Trials run `jax.vmap`ped in blocks of a fixed size per device (one compiled program
    for all of a process's devices, whatever the number of trials: the last block is
    padded), every device
    at once (on a CPU, one device per core by default: `JAXVIB_HOST_DEVICES`,
    `use_host_devices`). On a cluster
    (`jax.distributed.initialize()` in every process first) the blocks are split over the
    devices of all processes and the results gathered, so every process returns the whole
    result. `result.stats` reports compile and run time separately.

    **Samplers** (`sampler=`; `method=` is the deprecated spelling):

    - `"wishart"` (exact fast path; the default through `"auto"` wherever it is exact:
      `GaussianNoise`, an identifier that declares `gram_sufficient` (`ConfigurationSpace`,
      also `symmetric=True`, `known_mass`, or `StateSpace`), 0/1 weights). These estimators depend on the noisy data only through
      the Gram matrix $G = D^T W D$ of the raw columns $D = [a\ v\ x\ f]$, which for white
      Gaussian noise is noncentral Wishart. It is drawn exactly from the thin QR of the
      noise-free data and Bartlett's decomposition with O(q k) random numbers per trial
      (q raw columns, k of them noisy) instead of O(m k), and the identifier runs on a
      (q + k)-row square root of G: the same estimator, the same result codes (rank from
      the singular values of the column-scaled square root, as in the explicit path).
    - `"explicit"`: the reference: noise added to every sample, identification on the full
      noisy record (any noise model, any identifier).
    - `"gram"`: the explicit noise, compressed to a q x q square root of its Gram matrix
      before the identification (same random numbers as `"explicit"`, a q-row solve; the
      Gram matrix squares the condition number, so it loses digits when
      cond(Z)^2 * 1e-16 approaches the noise level).

    **Arguments:**

    - `study`: a [`jaxvib.Study`][].
    - `trials`: number of trials; `key`: a `jax.random.key(seed)`. The default threefry
      keys make the results independent of chunk size and device count; `impl="rbg"`
      keys work too, but their batching under `vmap` shares one stream per batch, so
      their results depend on the chunking.
    - `chunk_size`: trials per stored chunk and progress update (default: 8 blocks per
      device; blocks are ~16 MiB of work arrays, at most 512 trials). The per-device
      block is never longer than a device's share of `chunk_size`.
    - `devices`: devices to run on (default `jax.devices()`: all devices of all
      processes); the same number from every process.
    - `path`: a folder; each finished chunk is saved there (`chunk_000000.npz`, ... and
      `meta.json` with a hash of the settings) as it completes, and a rerun with the same
      settings resumes, loading finished chunks instead of recomputing them.
    - `progress`: show a progress bar with trials/s (tqdm if installed, else a line on
      stderr).
    - `sampler`: `"auto"` (default), `"wishart"`, `"explicit"` or `"gram"` (above).
    - `max_chunks`: compute at most this many new chunks, then return the partial result
      (`complete=False`); with `path` a later call resumes.
    - `bound`: also compute the Cramér-Rao bound of the experiment
      ([`jaxvib.cramer_rao`][]: one excitation, uniform `ts`, the noisy response channels)
      and store it in `summary["bound"]` beside the empirical errors: relative RMS bounds
      of `MinvK`, `MinvC`, `D1` and per-mode `frequency_std`, `damping_std`.

    **Returns:** a [`jaxvib.MonteCarloResult`][]. Its `summary` holds, over the
    successful trials, for the eigenvalue errors (`eigenvalue_real_error`,
    `eigenvalue_imag_error`: $\hat\lambda - \lambda$ per eigenvalue, whose `mean` is the
    bias; `eigenvalue_relative_error`: $|\hat\lambda-\lambda|/|\lambda|$), for each
    matrix's relative error (`matrix_relative_error`) and for each matrix entry's error
    (`estimate_error`): `mean`, `std`, `quantiles` (at `levels`) and their Monte Carlo
    standard errors `mean_se`, `std_se`, `quantiles_se`; plus `result_counts`.
    """
    if not isinstance(study, Study):
        raise TypeError(f"`study` must be a jaxvib.Study, got {type(study).__name__}.")
    method = renamed(
        sampler, method, new="sampler", old="method", where="monte_carlo", default="auto"
    )
    records = simulate_all(study, study.excitations)
    point = prepare(study, records, traced_noise(study.noise), fast=method in ("auto", "wishart"))
    res = _run_point(
        study,
        point,
        trials=trials,
        key=key,
        chunk_size=chunk_size,
        devices=devices,
        path=path,
        progress=progress,
        method=method,
        max_chunks=max_chunks,
        settings={},
        desc="monte_carlo",
    )
    return _with_bound(res, study, study.noise) if bound else res


def _with_bound(res, study, noise):
    from ._bound import study_bound

    summary = dict(res.summary)
    summary["bound"] = study_bound(study, noise)
    return eqx.tree_at(lambda r: r.summary, res, summary)


def sweep(
    study: Study,
    *,
    trials: int,
    key: jax.Array,
    noise_levels=None,
    sampling_intervals=None,
    record_lengths=None,
    excitations=None,
    chunk_size: int | None = None,
    devices=None,
    path=None,
    progress: bool = True,
    sampler: str = UNSET,
    method: str = UNSET,
    bound: bool = False,
) -> Sweep:
    """[`jaxvib.monte_carlo`][] over the Cartesian grid of the axes given, in one call.

    **Arguments** (each axis optional; an axis left out keeps the study's setting):

    - `noise_levels`: levels replacing the `GaussianNoise`'s `relative` (or `absolute`).
    - `sampling_intervals`: dt values, each a multiple of the spacing of `study.ts`
      (every k-th sample is kept through 0/1 weights: one simulation, one shape).
    - `record_lengths`: durations in seconds from `ts[0]` (also through 0/1 weights).
      Noise standard deviations stay those of the full base record, so a shorter or
      coarser record sees the same sensor noise.
    - `excitations`: a sequence of excitations (or tuples of them) to compare; each is
      simulated once.
    - the rest as in `monte_carlo`; with `path`, point i is stored in `path/point_000i`.
      `bound=True` stores the Cramér-Rao bound of each grid point in its summary (noise
      level and excitation axes only), for `jaxvib.plotting.plot_error_vs_noise`.

    Every grid point uses the same `key` (common random numbers), so differences between
    points are not blurred by independent noise draws.

    **Returns:** a [`jaxvib.Sweep`][] with `points` (grid coordinates) and `results`.
    """
    if not isinstance(study, Study):
        raise TypeError(f"`study` must be a jaxvib.Study, got {type(study).__name__}.")
    method = renamed(sampler, method, new="sampler", old="method", where="sweep", default="auto")
    axes = {}
    if noise_levels is not None:
        axes["noise_level"] = tuple(float(v) for v in np.atleast_1d(noise_levels))
    if sampling_intervals is not None:
        axes["sampling_interval"] = tuple(float(v) for v in np.atleast_1d(sampling_intervals))
    if record_lengths is not None:
        axes["record_length"] = tuple(float(v) for v in np.atleast_1d(record_lengths))
    exc_options = list(excitations) if excitations is not None else [study.excitation]
    if excitations is not None:
        axes["excitation"] = tuple(range(len(exc_options)))
    if bound and (sampling_intervals is not None or record_lengths is not None):
        raise ValueError(
            "bound=True applies to noise-level and excitation sweeps; the bound of "
            "subsampled or shortened records is not implemented."
        )
    sims = {}
    points, results = [], []
    grid = list(itertools.product(*axes.values())) if axes else [()]
    base_noise = traced_noise(study.noise)
    for j, combo in enumerate(grid):
        s = dict(zip(axes, combo, strict=True))
        ei = s.get("excitation", 0)
        exc = exc_options[ei]
        sub = dataclasses.replace(study, excitation=exc)
        if ei not in sims:
            sims[ei] = simulate_all(sub, sub.excitations)
        noise = with_level(study.noise, s["noise_level"]) if "noise_level" in s else base_noise
        point = prepare(
            sub,
            sims[ei],
            noise,
            dt=s.get("sampling_interval"),
            duration=s.get("record_length"),
            fast=method in ("auto", "wishart"),
        )
        res = _run_point(
            sub,
            point,
            trials=trials,
            key=key,
            chunk_size=chunk_size,
            devices=devices,
            path=None if path is None else f"{path}/point_{j:04d}",
            progress=progress,
            method=method,
            max_chunks=None,
            settings=s,
            desc=f"point {j + 1}/{len(grid)}",
        )
        if bound:
            lvl_noise = (
                with_level(study.noise, s["noise_level"]) if "noise_level" in s else study.noise
            )
            res = _with_bound(res, sub, lvl_noise)
        points.append(s)
        results.append(res)
    return Sweep(points=tuple(points), results=tuple(results), axes=axes)
