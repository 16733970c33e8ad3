"""The rollout data set written by `collect-rollouts` and read by `fit-latent` (HDF5, schema v1).

File layout (every dataset chunked along its first axis and compressed; `N` control steps over
all episodes, `E` episodes, `W` windows)::

    attrs   kind = "rollouts", schema_version = 1, complete (False until the writer closed it),
            feature_set, n_s, n_x, n_a, n_h, root_motion_index (3,), root_motion_sign (3,)
            (x[index] * sign = v_fwd [m/s], v_left [m/s], yaw_rate [rad/s]),
            control_dt [s], model_dt [s], stride (= model_dt / control_dt), K, window_hop,
            fall_margin_steps, collection_config / policy / env_config (JSON text),
            n_episodes, n_steps, n_windows, n_fell
    steps/  s (N, 197) f4   state observed at the control step
            x (N, n_x) f4   model features of s
            a (N, 36) f4    action applied after observing s (raw DeepMimic PD targets)
            h (N, n_h) f4   command applied at the step
            task (N,) i1    task id nearest to h (0 left, 1 straight, 2 right)
            pose (N, 3) f4  planar root pose (X, Y, yaw) at the step
            fall (N,) b     the action of this step led to a fall (last step of a fallen episode)
            episode (N,) i4, t (N,) i4   episode index, step index within the episode
    episodes/ start (E,) i8, length (E,) i4, fell (E,) b, task (E,) i1 (reset task),
            seed (E,) i8, schedule (E,) i1 (0 piecewise-constant, 1 smooth)
    windows/  start (W,) i8 first row of each window, episode (W,) i4
            Window frames are rows start + stride * k, k = 0..K-1; transition k uses the mean a and
            h over rows [start + stride k, start + stride (k+1)). Windows never reach a fall row
            (nor the `fall_margin_steps` rows before it): episodes that fall are kept but flagged.
    norm/     x_mean, x_std (n_x,), a_mean, a_std (36,) f4 over every non-fall row; count

Reading (`read_windows`) checks the schema version (`SchemaError`), completeness and layout
(`SchemaError`), emptiness and NaN/inf values (`DataError`, naming the episode), and the feature set
a model expects (`DataError`).
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dishctl.errors import ArtifactError, DataError, SchemaError
from dishctl.latent.io import ModelMeta

KIND = "rollouts"
SCHEMA_VERSION = 1
_STEP_FIELDS = {"s": np.float32, "x": np.float32, "a": np.float32, "h": np.float32, "task": np.int8,
                "pose": np.float32, "fall": np.bool_, "episode": np.int32, "t": np.int32}
_EPISODE_FIELDS = {"start": np.int64, "length": np.int32, "fell": np.bool_, "task": np.int8,
                   "seed": np.int64, "schedule": np.int8}


@dataclass
class EpisodeData:
    """One rollout, T control steps (see the module docstring for the meaning of each row)."""

    s: np.ndarray  # (T, n_s)
    x: np.ndarray  # (T, n_x)
    a: np.ndarray  # (T, n_a)
    h: np.ndarray  # (T, n_h)
    task: np.ndarray  # (T,)
    pose: np.ndarray  # (T, 3)
    fell: bool
    reset_task: int = 1
    seed: int = 0
    schedule: int = 0

    def __len__(self) -> int:
        return int(self.s.shape[0])


def window_starts(length: int, fell: bool, K: int, stride: int, hop: int, fall_margin: int = 0) -> np.ndarray:
    """First rows (within an episode of `length` rows) of the valid windows.

    A window uses rows start .. start + stride (K-1) as frames and the rows before its last frame
    for its transitions. In a fallen episode the last row is the fall row; windows must end before
    it by at least `fall_margin` rows."""
    last_ok = length - 1 - ((1 + fall_margin) if fell else 0)  # last row a frame may use
    n = last_ok - stride * (K - 1)
    return np.arange(0, n + 1, hop, dtype=np.int64) if n >= 0 else np.zeros(0, dtype=np.int64)


class RolloutWriter:
    """Streams episodes into a rollout file; memory does not grow with the number of episodes.

    Use as a context manager; `complete` is set only by a clean `close()`, so a crashed collection
    leaves a file the reader refuses."""

    def __init__(self, path: str | Path, *, feature_set: str, n_s: int, n_x: int, n_a: int, n_h: int,
                 root_motion_index, root_motion_sign, control_dt: float, model_dt: float, K: int,
                 window_hop: int, fall_margin_steps: int = 0, collection_config: dict | None = None,
                 policy: dict | None = None, env_config: dict | None = None, compression: str = "gzip",
                 chunk_rows: int = 1024):
        import h5py

        stride = model_dt / control_dt
        if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
            raise DataError(f"model_dt {model_dt} s is not a whole number of control steps of {control_dt} s")
        self.path = Path(path)
        self.stride, self.K, self.hop, self.fall_margin = int(round(stride)), int(K), int(window_hop), int(fall_margin_steps)
        self.dims = {"s": n_s, "x": n_x, "a": n_a, "h": n_h, "pose": 3}
        self.f = h5py.File(self.path, "w")
        f = self.f
        f.attrs.update({
            "kind": KIND, "schema_version": SCHEMA_VERSION, "complete": False, "feature_set": feature_set,
            "n_s": n_s, "n_x": n_x, "n_a": n_a, "n_h": n_h,
            "root_motion_index": np.asarray(root_motion_index, dtype=np.int64),
            "root_motion_sign": np.asarray(root_motion_sign, dtype=np.float64),
            "control_dt": float(control_dt), "model_dt": float(model_dt), "stride": self.stride, "K": self.K,
            "window_hop": self.hop, "fall_margin_steps": self.fall_margin,
            "collection_config": json.dumps(collection_config or {}, sort_keys=True, default=str),
            "policy": json.dumps(policy or {}, sort_keys=True, default=str),
            "env_config": json.dumps(env_config or {}, sort_keys=True, default=str),
        })
        comp = None if compression == "none" else compression
        opts: dict[str, Any] = {"compression": comp, "shuffle": comp is not None}
        if comp == "gzip":
            opts["compression_opts"] = 4
        for name, dt in _STEP_FIELDS.items():
            dim = self.dims.get(name)
            shape, maxshape = ((0, dim), (None, dim)) if dim else ((0,), (None,))
            chunks = (chunk_rows, dim) if dim else (chunk_rows,)
            f.create_dataset(f"steps/{name}", shape=shape, maxshape=maxshape, dtype=dt, chunks=chunks, **opts)
        for name, dt in _EPISODE_FIELDS.items():
            f.create_dataset(f"episodes/{name}", shape=(0,), maxshape=(None,), dtype=dt, chunks=(256,))
        for name, dt in (("start", np.int64), ("episode", np.int32)):
            f.create_dataset(f"windows/{name}", shape=(0,), maxshape=(None,), dtype=dt, chunks=(4096,), **opts)
        self._n = self._e = self._w = self._fell = 0
        self._sum = np.zeros(n_x)
        self._sq = np.zeros(n_x)
        self._asum = np.zeros(n_a)
        self._asq = np.zeros(n_a)
        self._count = 0
        self.summary: dict[str, Any] = {}

    def __enter__(self) -> "RolloutWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.f.close()

    @staticmethod
    def _append(ds, values: np.ndarray) -> None:
        n0 = ds.shape[0]
        ds.resize(n0 + len(values), axis=0)
        ds[n0:] = values

    def append(self, ep: EpisodeData) -> int:
        """Write one episode; returns its number of windows."""
        T = len(ep)
        if T == 0:
            return 0
        for name, dim in self.dims.items():
            arr = getattr(ep, name)
            if arr.shape != (T, dim):
                raise DataError(f"episode {self._e}: {name} has shape {arr.shape}, expected {(T, dim)}")
        fall = np.zeros(T, dtype=bool)
        fall[-1] = bool(ep.fell)
        rows = {"s": ep.s, "x": ep.x, "a": ep.a, "h": ep.h, "task": ep.task, "pose": ep.pose, "fall": fall,
                "episode": np.full(T, self._e), "t": np.arange(T)}
        for name, dt in _STEP_FIELDS.items():
            self._append(self.f[f"steps/{name}"], np.asarray(rows[name], dtype=dt))
        ep_row = {"start": self._n, "length": T, "fell": ep.fell, "task": ep.reset_task, "seed": ep.seed,
                  "schedule": ep.schedule}
        for name, dt in _EPISODE_FIELDS.items():
            self._append(self.f[f"episodes/{name}"], np.asarray([ep_row[name]], dtype=dt))
        starts = window_starts(T, ep.fell, self.K, self.stride, self.hop, self.fall_margin)
        self._append(self.f["windows/start"], starts + self._n)
        self._append(self.f["windows/episode"], np.full(len(starts), self._e, dtype=np.int32))
        ok = ~fall
        x = np.asarray(ep.x[ok], dtype=np.float64)
        a = np.asarray(ep.a[ok], dtype=np.float64)
        self._sum += x.sum(0)
        self._sq += (x * x).sum(0)
        self._asum += a.sum(0)
        self._asq += (a * a).sum(0)
        self._count += len(x)
        self._n += T
        self._e += 1
        self._w += len(starts)
        self._fell += int(bool(ep.fell))
        return len(starts)

    def close(self) -> dict[str, Any]:
        """Write the normalisation and the totals, mark the file complete, close it."""
        f = self.f
        c = max(self._count, 1)
        xm, am = self._sum / c, self._asum / c
        with np.errstate(invalid="ignore"):  # NaN data is reported by the reader, with its episode
            xs = np.sqrt(np.maximum(self._sq / c - xm * xm, 0.0))
            as_ = np.sqrt(np.maximum(self._asq / c - am * am, 0.0))
        for name, v in (("x_mean", xm), ("x_std", xs), ("a_mean", am), ("a_std", as_)):
            f.create_dataset(f"norm/{name}", data=v.astype(np.float32))
        f.create_dataset("norm/count", data=np.int64(self._count))
        summary = {"n_episodes": self._e, "n_steps": self._n, "n_windows": self._w, "n_fell": self._fell}
        f.attrs.update(summary)
        f.attrs["complete"] = True
        f.close()
        self.summary = summary
        return summary


@dataclass
class WindowSet:
    """Training windows in memory (raw units) and what a model needs to know about them."""

    x: np.ndarray  # (W, K, n_x) features at the window frames
    h: np.ndarray  # (W, K-1, n_h) mean command over each transition
    a: np.ndarray  # (W, K-1, n_a) mean action over each transition
    episode: np.ndarray  # (W,) episode index
    meta: ModelMeta
    x_mean: np.ndarray
    x_std: np.ndarray
    a_mean: np.ndarray
    a_std: np.ndarray
    dt: float = 0.1
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def K(self) -> int:
        return int(self.x.shape[1])

    def subset(self, idx: np.ndarray) -> "WindowSet":
        return WindowSet(self.x[idx], self.h[idx], self.a[idx], self.episode[idx], self.meta, self.x_mean,
                         self.x_std, self.a_mean, self.a_std, self.dt, self.attrs)

    def split_by_episode(self, holdout_fraction: float, rng: np.random.Generator) -> tuple["WindowSet", "WindowSet"]:
        """(train, held-out): whole episodes are held out, so overlapping windows never leak."""
        eps = np.unique(self.episode)
        n_hold = int(round(holdout_fraction * len(eps)))
        if holdout_fraction > 0 and len(eps) > 1:
            n_hold = min(max(n_hold, 1), len(eps) - 1)
        held_eps = rng.permutation(eps)[:n_hold]
        held = np.isin(self.episode, held_eps)
        return self.subset(np.flatnonzero(~held)), self.subset(np.flatnonzero(held))

    @classmethod
    def from_arrays(cls, x: np.ndarray, h: np.ndarray, a: np.ndarray, episode: np.ndarray, meta: ModelMeta,
                    dt: float = 0.1) -> "WindowSet":
        """Windows from arrays (normalisation from their own frames); used for synthetic data."""
        xf = x.reshape(-1, x.shape[-1]).astype(np.float64)
        af = a.reshape(-1, a.shape[-1]).astype(np.float64)
        return cls(x.astype(np.float32), h.astype(np.float32), a.astype(np.float32), np.asarray(episode), meta,
                   xf.mean(0).astype(np.float32), xf.std(0).astype(np.float32),
                   af.mean(0).astype(np.float32), af.std(0).astype(np.float32), dt)


def _attr_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def open_rollouts(path: str | Path):
    """Open a rollout file read-only after checking kind, schema version and completeness."""
    import h5py

    from dishctl.store import check_h5_schema

    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: rollout file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SchemaError(f"{path}: not an HDF5 file ({exc})") from None
    try:
        ver = check_h5_schema(f, KIND, SCHEMA_VERSION, str(path))
        if ver != SCHEMA_VERSION:
            raise SchemaError(f"{path}: rollouts schema_version {ver} is not readable by this dishctl (reads {SCHEMA_VERSION})")
        if not bool(f.attrs.get("complete", False)):
            raise SchemaError(f"{path}: incomplete rollout file (the collection did not finish)")
        missing = [n for n in [f"steps/{k}" for k in _STEP_FIELDS] + [f"episodes/{k}" for k in _EPISODE_FIELDS]
                   + ["windows/start", "windows/episode", "norm/x_mean", "norm/x_std", "norm/a_mean", "norm/a_std"]
                   if n not in f]
        if missing:
            raise SchemaError(f"{path}: rollout file lacks {', '.join(missing)}")
    except Exception:
        f.close()
        raise
    return f


@contextlib.contextmanager
def _reading(path: str | Path):
    """`open_rollouts`, with an HDF5 read error inside (a corrupt chunk: h5py's OSError) turned
    into one line naming the file."""
    f = open_rollouts(path)
    try:
        yield f
    except OSError as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise DataError(f"{path}: corrupt HDF5 data, a dataset could not be read ({first[:160]})") from None
    finally:
        f.close()


def read_attrs(path: str | Path) -> dict[str, Any]:
    """The file's attributes as plain Python values (JSON fields decoded)."""
    with _reading(path) as f:
        return _attrs(f)


def _attrs(f) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in f.attrs.items():
        if k in ("collection_config", "policy", "env_config"):
            out[k] = json.loads(_attr_str(v))
        elif isinstance(v, (bytes, str)):
            out[k] = _attr_str(v)
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, np.generic):
            out[k] = v.item()
        else:
            out[k] = v
    return out


def _check_finite(f, path: Path) -> None:
    """DataError naming the first episode whose rows hold NaN/inf (read one episode at a time)."""
    starts = f["episodes/start"][:]
    lengths = f["episodes/length"][:]
    for name in ("x", "a", "h", "s", "pose"):
        ds = f[f"steps/{name}"]
        for e, (s0, n) in enumerate(zip(starts, lengths)):
            block = ds[int(s0):int(s0) + int(n)]
            bad = ~np.isfinite(block)
            if bad.any():
                row = int(np.flatnonzero(bad.any(axis=tuple(range(1, bad.ndim))))[0])
                raise DataError(f"{path}: steps/{name} has NaN/inf in episode {e} (step {row} of that episode)")


def read_windows(path: str | Path, expect_feature_set: str | None = None, K: int | None = None,
                 window_hop: int | None = None, check_finite: bool = True) -> WindowSet:
    """Load the training windows of a rollout file into memory.

    `K` / `window_hop` other than the file's recompute the windows from the per-step data (same
    rules: within an episode, never reaching a fall). `expect_feature_set` guards against fitting
    or evaluating a model on features it was not built for."""
    path = Path(path)
    with _reading(path) as f:
        attrs = _attrs(f)
        fs = attrs["feature_set"]
        if expect_feature_set is not None and fs != expect_feature_set:
            raise DataError(f"{path}: rollouts have feature set {fs!r}, the model expects {expect_feature_set!r}")
        n_x = int(attrs["n_x"])
        if f["steps/x"].shape[1:] != (n_x,):
            raise SchemaError(f"{path}: steps/x has shape {f['steps/x'].shape}, attribute n_x = {n_x}")
        if int(attrs.get("n_episodes", 0)) == 0 or f["episodes/start"].shape[0] == 0:
            raise DataError(f"{path}: the rollout file holds no episodes")
        if check_finite:
            _check_finite(f, path)
        stride = int(attrs["stride"])
        K = int(attrs["K"]) if K is None else int(K)
        hop = int(attrs["window_hop"]) if window_hop is None else int(window_hop)
        if K == int(attrs["K"]) and hop == int(attrs["window_hop"]):
            starts = f["windows/start"][:]
            w_ep = f["windows/episode"][:]
        else:
            st, ln, fl = f["episodes/start"][:], f["episodes/length"][:], f["episodes/fell"][:]
            per = [window_starts(int(n), bool(fe), K, stride, hop, int(attrs["fall_margin_steps"])) + int(s0)
                   for s0, n, fe in zip(st, ln, fl)]
            starts = np.concatenate(per) if per else np.zeros(0, np.int64)
            w_ep = np.concatenate([np.full(len(p), e, np.int32) for e, p in enumerate(per)]) if per else np.zeros(0, np.int32)
        if len(starts) == 0:
            raise DataError(f"{path}: no training windows of K={K} steps (episodes too short or all falling)")
        x_all = f["steps/x"][:]
        a_all = f["steps/a"][:].astype(np.float64)
        h_all = f["steps/h"][:].astype(np.float64)
        norm = {k: f[f"norm/{k}"][:] for k in ("x_mean", "x_std", "a_mean", "a_std")}
    frames = starts[:, None] + stride * np.arange(K)[None, :]  # (W, K)
    x = x_all[frames]
    # Mean action / command over each transition's `stride` rows, via cumulative sums.
    def interval_mean(v: np.ndarray) -> np.ndarray:
        c = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0)])
        t0 = frames[:, :-1]
        return ((c[t0 + stride] - c[t0]) / stride).astype(np.float32)

    meta = ModelMeta(feature_set=fs, n_x=n_x, root_motion_index=attrs["root_motion_index"],
                     root_motion_sign=attrs["root_motion_sign"], n_a=int(attrs["n_a"]), n_h=int(attrs["n_h"]))
    return WindowSet(x=x.astype(np.float32), h=interval_mean(h_all), a=interval_mean(a_all), episode=w_ep.astype(np.int64),
                     meta=meta, dt=float(attrs["model_dt"]), attrs=attrs, **norm)


@dataclass
class EpisodeSequence:
    """One whole episode at the model rate (every `stride`-th control step), for open-loop checks.

    x (T, n_x) features at the frames, pose (T, 3) planar root pose (X, Y, yaw) at the frames,
    h (T-1, n_h) / a (T-1, n_a) mean command / action over each transition (as in the windows)."""

    x: np.ndarray
    h: np.ndarray
    a: np.ndarray
    pose: np.ndarray
    episode: int = 0

    def __len__(self) -> int:
        return int(self.x.shape[0])


def read_episodes(path: str | Path, episodes: list[int] | np.ndarray | None = None) -> list[EpisodeSequence]:
    """Episodes of a rollout file at the model rate (all, or those listed), without the fall row
    (nor the `fall_margin_steps` rows before it) of an episode that fell."""
    path = Path(path)
    out: list[EpisodeSequence] = []
    with _reading(path) as f:
        stride, margin = int(f.attrs["stride"]), int(f.attrs["fall_margin_steps"])
        st, ln, fl = f["episodes/start"][:], f["episodes/length"][:], f["episodes/fell"][:]
        want = range(len(st)) if episodes is None else [int(e) for e in episodes]
        for e in want:
            if not 0 <= e < len(st):
                raise DataError(f"{path}: no episode {e} (the file holds {len(st)})")
            s0, n = int(st[e]), int(ln[e]) - ((1 + margin) if fl[e] else 0)
            if n < 1:
                continue
            rows = slice(s0, s0 + n)
            x, pose = f["steps/x"][rows], f["steps/pose"][rows].astype(np.float64)
            a, h = f["steps/a"][rows].astype(np.float64), f["steps/h"][rows].astype(np.float64)
            T = (n - 1) // stride + 1
            frames = stride * np.arange(T)

            def interval_mean(v: np.ndarray, t0: np.ndarray = frames[:-1]) -> np.ndarray:
                c = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0)])
                return ((c[t0 + stride] - c[t0]) / stride).astype(np.float32)

            out.append(EpisodeSequence(x=x[frames].astype(np.float32), h=interval_mean(h), a=interval_mean(a),
                                       pose=pose[frames], episode=e))
    return out
