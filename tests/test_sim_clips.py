"""Clips: loading and its errors, interpolation, looping, and the reference kinematics."""

import json
import math

import numpy as np
import pytest

from dishctl.errors import DataError
from dishctl.sim._quat import heading
from dishctl.sim.clips import load_clip, resolve_clip_path
from dishctl.sim.kinematics import ReferenceMotion

WALKER = ["walker/turn_left1.txt", "walker/0walk_forward.txt", "walker/turn_right1.txt"]


@pytest.fixture(scope="module")
def refs():
    return {c: ReferenceMotion(c) for c in WALKER}


def test_load_walker_clip():
    clip = load_clip("walker/0walk_forward.txt")
    assert clip.n_frames == 38 and clip.loop
    assert clip.cycle_time == pytest.approx(37 / 30)
    assert np.allclose(np.linalg.norm(clip.root_orn, axis=1), 1.0)
    assert resolve_clip_path("humanoid3d_walk").name == "humanoid3d_walk.txt"


def _write(tmp_path, obj, name="clip.txt"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda F: F[2].pop(), r"frame 2: expected a list of 44"),
        (lambda F: F[3].__setitem__(5, "x"), r"frame 3: contains a non-number"),
        (lambda F: F[1].__setitem__(0, -0.1), r"frame 1: duration must be > 0"),
        (lambda F: F[4].__setitem__(slice(8, 12), [0, 0, 0, 0]), r"frame 4: zero quaternion"),
        (lambda F: F[0].__setitem__(7, float("nan")), r"frame 0: contains a non-finite"),
    ],
)
def test_malformed_frame_names_file_and_frame(tmp_path, mutate, match):
    data = json.loads(resolve_clip_path("walker/0walk_forward.txt").read_text())
    mutate(data["Frames"])
    p = _write(tmp_path, json.dumps(data).replace("NaN", "NaN"))
    with pytest.raises(DataError, match=match) as e:
        load_clip(p)
    assert str(p) in str(e.value)


def test_malformed_file(tmp_path):
    with pytest.raises(DataError, match=r"not valid JSON \(line 1"):
        load_clip(_write(tmp_path, "{ not json", "a.txt"))
    with pytest.raises(DataError, match="'Frames'"):
        load_clip(_write(tmp_path, {"Loop": "wrap"}, "b.txt"))
    with pytest.raises(DataError, match="not found"):
        load_clip(tmp_path / "missing.txt")


def test_interpolation_hits_key_frames_and_slerps():
    clip = load_clip("walker/turn_left1.txt")
    p, q, j = clip.pose(5, 0.0)
    assert np.allclose(p, clip.root_pos[5]) and np.allclose(q, clip.root_orn[5]) and np.allclose(j, clip.joints[5])
    p, q, j = clip.pose(5, 1.0)
    assert np.allclose(p, clip.root_pos[6]) and np.allclose(j, clip.joints[6])
    _, q, _ = clip.pose(5, 0.5)  # slerp midpoint: equal angles to both ends
    a0 = abs(float(q @ clip.root_orn[5]))
    a1 = abs(float(q @ clip.root_orn[6]))
    assert a0 == pytest.approx(a1, abs=1e-12) and np.linalg.norm(q) == pytest.approx(1.0)


@pytest.mark.parametrize("clip, deg", [(WALKER[0], 55.6), (WALKER[1], -2.6), (WALKER[2], -53.1)])
def test_turning_clips_turn_per_cycle_and_keep_turning(refs, clip, deg):
    ref = refs[clip]
    assert math.degrees(ref.yaw_per_cycle()) == pytest.approx(deg, abs=0.5)
    T = ref.cycle_time
    yaws = np.unwrap([float(heading(ref.frame(t).root_orn)) for t in np.linspace(0.0, 3 * T, 200)])
    assert math.degrees(yaws[-1] - yaws[0]) == pytest.approx(3 * math.degrees(ref.yaw_per_cycle()), abs=1.0)


def test_loop_is_continuous_across_cycles(refs):
    ref = refs[WALKER[0]]
    T = ref.cycle_time
    a, b = ref.frame(2 * T - 1e-9), ref.frame(2 * T + 1e-9)
    # The next cycle starts where this one ended: same horizontal root position and heading (the
    # walker clips' last and first poses differ by up to ~0.3 rad per joint: the mocap cut).
    assert np.allclose(a.root_pos[[0, 2]], b.root_pos[[0, 2]], atol=1e-6)
    assert float(heading(a.root_orn)) == pytest.approx(float(heading(b.root_orn)), abs=1e-6)


def test_without_loop_heading_only_the_position_carries_over():
    ref = ReferenceMotion(WALKER[0], loop_heading=False)
    T = ref.cycle_time
    assert float(heading(ref.frame(T).root_orn)) == pytest.approx(float(heading(ref.frame(0.0).root_orn)), abs=1e-9)
    assert not np.allclose(ref.frame(T).root_pos[[0, 2]], ref.frame(0.0).root_pos[[0, 2]], atol=0.1)


def test_reference_velocities_match_finite_differences(refs):
    """The FK grid's link / COM velocities are the derivatives of its positions (mid-segment)."""
    ref = refs[WALKER[1]]
    dt = 1e-4
    for t in ((6 + 0.4) / 30, (15 + 0.7) / 30, (40 + 0.5) / 30):  # inside key-frame segments
        a, b, m = ref.frame(t - dt), ref.frame(t + dt), ref.frame(t)
        assert np.allclose((b.link_pos - a.link_pos) / (2 * dt), m.link_vel, atol=2e-2)
        assert np.allclose((b.com_pos - a.com_pos) / (2 * dt), m.com_vel, atol=2e-2)
        assert np.allclose((b.root_pos - a.root_pos) / (2 * dt), m.root_vel, atol=1e-6)
