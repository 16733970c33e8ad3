"""The rollout HDF5 format: round trip, windows, normalisation, and every bad input the reader
must refuse (wrong schema, wrong feature set, NaNs with the episode index, empty files)."""

from __future__ import annotations

import json
import tracemalloc

import h5py
import numpy as np
import pytest

from dishctl.errors import DataError, SchemaError
from dishctl.latent.commands import nearest_task, sample_schedule
from dishctl.latent.config import CommandScheduleConfig
from dishctl.latent.rollouts import EpisodeData, RolloutWriter, read_attrs, read_windows, window_starts

N_S, N_X, N_A, N_H = 197, 6, 4, 1


def _episode(rng: np.random.Generator, T: int, fell: bool = False, offset: float = 0.0) -> EpisodeData:
    s = rng.standard_normal((T, N_S)).astype(np.float32)
    x = (np.arange(T)[:, None] + offset + 0.01 * np.arange(N_X)[None]).astype(np.float32)  # row id in x[:, 0]
    a = rng.standard_normal((T, N_A)).astype(np.float32)
    h = rng.uniform(-1, 1, (T, N_H)).astype(np.float32)
    pose = rng.standard_normal((T, 3)).astype(np.float32)
    return EpisodeData(s=s, x=x, a=a, h=h, task=nearest_task(h), pose=pose, fell=fell, seed=int(T))


def _writer(path, **kw) -> RolloutWriter:
    args = dict(feature_set="test6", n_s=N_S, n_x=N_X, n_a=N_A, n_h=N_H, root_motion_index=[0, 1, 2],
                root_motion_sign=[1, -1, 1], control_dt=1 / 30, model_dt=0.1, K=4, window_hop=2,
                collection_config={"episodes": 3}, policy={"kind": "test"}, chunk_rows=64)
    args.update(kw)
    return RolloutWriter(path, **args)


def _write(path, episodes) -> None:
    with _writer(path) as w:
        for ep in episodes:
            w.append(ep)


def test_window_starts_stay_inside_episodes_and_before_falls():
    # K=4 frames at stride 3 span 10 rows; the last row of a fallen episode is the fall row.
    assert window_starts(10, False, 4, 3, 1).tolist() == [0]
    assert window_starts(12, False, 4, 3, 1).tolist() == [0, 1, 2]
    assert window_starts(12, True, 4, 3, 1).tolist() == [0, 1]
    assert window_starts(12, True, 4, 3, 1, fall_margin=1).tolist() == [0]
    assert window_starts(9, False, 4, 3, 1).size == 0


def test_round_trip_windows_normalisation_and_layout(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_episode(rng, 40), _episode(rng, 30, fell=True, offset=100.0), _episode(rng, 25, offset=200.0)]
    path = tmp_path / "r.h5"
    _write(path, eps)
    attrs = read_attrs(path)
    assert attrs["schema_version"] == 1 and attrs["kind"] == "rollouts" and attrs["complete"]
    assert attrs["feature_set"] == "test6" and attrs["stride"] == 3
    assert attrs["root_motion_index"] == [0, 1, 2] and attrs["root_motion_sign"] == [1.0, -1.0, 1.0]
    assert attrs["collection_config"] == {"episodes": 3} and attrs["n_fell"] == 1
    with h5py.File(path) as f:
        assert f["steps/s"].chunks is not None and f["steps/s"].compression == "gzip"
        assert f["steps/fall"][:].sum() == 1 and f["steps/fall"][40 + 29]
        assert f["steps/episode"][:].tolist() == [0] * 40 + [1] * 30 + [2] * 25
    ws = read_windows(path, expect_feature_set="test6")
    stride, K = 3, 4
    # frames are every third row of one episode; x[:, 0] encodes the row index and episode offset
    assert ws.x.shape[1:] == (K, N_X) and ws.h.shape[1:] == (K - 1, N_H) and ws.a.shape[1:] == (K - 1, N_A)
    d = np.diff(ws.x[:, :, 0], axis=1)
    np.testing.assert_allclose(d, stride)
    assert set(np.unique(ws.episode)) == {0, 1, 2}
    # no window of the fallen episode reaches its last (fall) row 29
    last_rows_ep1 = ws.x[ws.episode == 1][:, -1, 0] - 100.0
    assert last_rows_ep1.max() < 29
    # transition inputs are the mean over each transition's three control steps
    i = 5
    start = int(round(ws.x[i, 0, 0] - [0.0, 100.0, 200.0][ws.episode[i]]))
    ep = eps[ws.episode[i]]
    np.testing.assert_allclose(ws.h[i, 0], ep.h[start:start + 3].mean(0), rtol=1e-5)
    np.testing.assert_allclose(ws.a[i, 2], ep.a[start + 6:start + 9].mean(0), rtol=1e-5)
    # normalisation over every non-fall row
    allx = np.concatenate([eps[0].x, eps[1].x[:-1], eps[2].x]).astype(np.float64)
    np.testing.assert_allclose(ws.x_mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(ws.x_std, allx.std(0), rtol=1e-4)
    # other window lengths are recomputed from the per-step rows
    ws6 = read_windows(path, K=6, window_hop=1)
    assert ws6.K == 6 and len(ws6) == (40 - 15) + (30 - 2 - 15 + 1) + (25 - 15)


def test_wrong_schema_version_kind_incomplete_and_missing_datasets_are_refused(tmp_path):
    rng = np.random.default_rng(1)
    good = tmp_path / "good.h5"
    _write(good, [_episode(rng, 40)])
    for attr, value, match in [("schema_version", 2, "newer"), ("kind", "checkpoints", "expected 'rollouts'"),
                               ("complete", False, "incomplete")]:
        p = tmp_path / f"{attr}.h5"
        p.write_bytes(good.read_bytes())
        with h5py.File(p, "a") as f:
            f.attrs[attr] = value
        with pytest.raises(SchemaError, match=match):
            read_windows(p)
    p = tmp_path / "nover.h5"
    p.write_bytes(good.read_bytes())
    with h5py.File(p, "a") as f:
        del f.attrs["schema_version"]
    with pytest.raises(SchemaError, match="no schema_version"):
        read_windows(p)
    p = tmp_path / "missing.h5"
    p.write_bytes(good.read_bytes())
    with h5py.File(p, "a") as f:
        del f["steps/a"]
    with pytest.raises(SchemaError, match="steps/a"):
        read_windows(p)
    p = tmp_path / "text.h5"
    p.write_text("not hdf5")
    with pytest.raises(SchemaError, match="not an HDF5 file"):
        read_windows(p)


def test_feature_set_mismatch_is_refused(tmp_path):
    p = tmp_path / "r.h5"
    _write(p, [_episode(np.random.default_rng(2), 40)])
    with pytest.raises(DataError, match="feature set 'test6'.*expects 'vel90'"):
        read_windows(p, expect_feature_set="vel90")


def test_nans_are_reported_with_the_episode_index(tmp_path):
    rng = np.random.default_rng(3)
    eps = [_episode(rng, 40) for _ in range(4)]
    eps[2].x[17, 3] = np.nan
    p = tmp_path / "nan.h5"
    _write(p, eps)
    with pytest.raises(DataError, match=r"steps/x has NaN/inf in episode 2 \(step 17"):
        read_windows(p)
    eps = [_episode(rng, 40) for _ in range(3)]
    eps[1].a[3, 0] = np.inf
    _write(p, eps)
    with pytest.raises(DataError, match="steps/a has NaN/inf in episode 1"):
        read_windows(p)


def test_empty_file_and_files_without_windows_are_refused(tmp_path):
    p = tmp_path / "empty.h5"
    _write(p, [])
    with pytest.raises(DataError, match="no episodes"):
        read_windows(p)
    _write(p, [_episode(np.random.default_rng(4), 8)])  # shorter than one window
    with pytest.raises(DataError, match="no training windows"):
        read_windows(p)


def test_writer_memory_does_not_grow_with_the_number_of_episodes(tmp_path):
    rng = np.random.default_rng(5)
    ep = _episode(rng, 300)
    tracemalloc.start()
    with _writer(tmp_path / "big.h5") as w:
        for _ in range(10):
            w.append(ep)
        after_10 = tracemalloc.get_traced_memory()[0]
        for _ in range(100):
            w.append(ep)
        after_110 = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    one_episode = ep.s.nbytes + ep.x.nbytes + ep.a.nbytes
    assert after_110 - after_10 < one_episode  # 100 more episodes (~24 MB) leave no trace in memory
    assert read_attrs(tmp_path / "big.h5")["n_steps"] == 110 * 300


def test_command_schedule_covers_the_trained_range_and_beyond():
    cfg = CommandScheduleConfig()
    rng = np.random.default_rng(6)
    hs, kinds = [], set()
    for _ in range(40):
        h, kind = sample_schedule(600, 1 / 30, cfg, rng)
        assert h.shape == (600, 1) and np.abs(h).max() <= cfg.h_max + 1e-6
        kinds.add(kind)
        hs.append(h)
        if kind == "smooth":
            assert np.abs(np.diff(h[:, 0])).max() < 0.1  # smooth at 30 Hz
        else:
            assert len(np.unique(h)) <= 600 * (1 / 30) / cfg.hold_seconds[0] + 1
    allh = np.concatenate(hs)
    assert kinds == {"piecewise", "smooth"}
    assert allh.min() < -1.0 and allh.max() > 1.0  # beyond the trained range
    assert np.isin([-1.0, 0.0, 1.0], allh).all()  # and the task levels themselves
    assert json.dumps(cfg.model_dump())  # documented config is plain data


def test_a_corrupt_chunk_is_one_line_naming_the_file(tmp_path):
    import h5py

    p = tmp_path / "corrupt.h5"
    rng = np.random.default_rng(6)
    _write(p, [_episode(rng, 40) for _ in range(3)])
    with h5py.File(p, "r") as f:
        info = f["steps/x"].id.get_chunk_info(0)  # the first gzip chunk of the features
    with open(p, "r+b") as fh:
        fh.seek(info.byte_offset + 16)
        fh.write(b"\xff" * 64)
    with pytest.raises(DataError, match=r"corrupt\.h5: corrupt HDF5 data, a dataset could not be read") as exc:
        read_windows(p)
    assert "\n" not in str(exc.value)
