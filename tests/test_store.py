"""Trajectory library storage: lookup against brute force, file format, refusals."""

import itertools
import json
import time

import numpy as np
import pytest

import rt_balance as rb
from rt_balance.library import store
from rt_balance.library.store import LibraryFileError, TrajectoryLibrary

D_PRIME = np.array([1.0, 1.0, 0.1, 0.1])


@pytest.fixture(scope="module")
def robot():
    return rb.Robot.paper()


def synthetic(robot, seed=0, n_knots=120):
    """Trajectories on an adaptive-looking grid: p edges uneven, three r rows."""
    rng = np.random.default_rng(seed)
    trajs, pushes, regions, kinds = [], [], [], []
    r_rows = [(0.0, 0.15, 0.0), (0.15, 0.45, 0.3), (0.45, 0.653, 0.6)]
    p_edges = [-80.0, -41.0, -17.0, -3.0, 3.0, 14.0, 33.0, 80.0]
    for r_lo, r_hi, r in r_rows:
        for p_lo, p_hi in itertools.pairwise(p_edges):
            xs = rng.normal(size=(n_knots + 1, 4)) * [0.1, 0.3, 1.0, 2.0]
            us = rng.normal(size=(n_knots, 2)) * 10
            K = rng.normal(size=(n_knots, 2, 4))
            trajs.append((xs, us, K))
            pushes.append((0.5 * (p_lo + p_hi), r))
            regions.append((p_lo, p_hi, r_lo, r_hi))
            kinds.append("constant")
    # Impulse trajectories share the zero-push region of the middle row.
    for _ in range(3):
        xs = rng.normal(size=(n_knots + 1, 4))
        trajs.append((xs, rng.normal(size=(n_knots, 2)), rng.normal(size=(n_knots, 2, 4))))
        pushes.append((0.0, 0.0))
        regions.append((-3.0, 3.0, 0.15, 0.45))
        kinds.append("impulse")
    return TrajectoryLibrary.from_trajectories(
        robot, trajs, np.array(pushes), np.array(regions), kinds, settings={"what": "synthetic"}
    )


def brute_force(lib, x, p, r):
    reg = lib.arrays["region"]
    p_c = np.clip(p, reg[:, 0].min(), reg[:, 1].max() - 1e-9)
    r_c = np.clip(r, reg[:, 2].min(), reg[:, 3].max() - 1e-9)
    best = (np.inf, None)
    for t in range(lib.size):
        p_lo, p_hi, r_lo, r_hi = reg[t]
        if not (p_lo <= p_c < p_hi and r_lo <= r_c < r_hi):
            continue
        xs = lib.trajectory(t)[0]
        d = ((xs - x) ** 2 * D_PRIME).sum(1)
        k = int(d.argmin())
        if d[k] < best[0]:
            best = (d[k], (t, k))
    return best[1]


def test_lookup_matches_brute_force(robot):
    lib = synthetic(robot)
    rng = np.random.default_rng(1)
    for _ in range(300):
        x = rng.normal(size=4) * [0.1, 0.3, 1.0, 2.0]
        p, r = rng.uniform(-100, 100), rng.uniform(-0.1, 0.7)
        got = lib.lookup(x, p, r)
        t, k = brute_force(lib, x, p, r)
        assert (got.traj, got.knot) == (t, k)
        xs, us, K = lib.trajectory(t)
        np.testing.assert_array_equal(got.x_bar, xs[k])
        np.testing.assert_array_equal(got.u_bar, us[k])
        np.testing.assert_array_equal(got.K_bar, K[k])


def unchecked(lib):
    """The same library without a robot: every neighbouring pair is blended."""
    return TrajectoryLibrary(dict(lib.arrays), lib.settings, lib.model_hash)


def brute_force_blend(lib, x, p, r):
    """D'-distance, x_bar, u_bar, K_bar of the closest knot of the blend, or of the cell's
    impulse trajectories, by brute force over whole trajectories."""
    a = lib.arrays
    reg, push = a["region"], a["push"]
    rows = np.unique(reg[:, 2:].ravel())
    r_c = np.clip(r, rows[0], rows[-1] - 1e-9)
    row = (reg[:, 2] <= r_c) & (r_c < reg[:, 3])
    constant = np.flatnonzero(row & (a["kind"] == 0))
    ps = push[constant, 0]
    order = np.argsort(ps)
    ps, constant = ps[order], constant[order]
    s = int(np.clip(np.searchsorted(ps, p, side="right") - 1, 0, len(ps) - 2))
    w = float(np.clip((p - ps[s]) / (ps[s + 1] - ps[s]), 0.0, 1.0))
    (xi, ui, Ki), (xj, uj, Kj) = lib.trajectory(constant[s]), lib.trajectory(constant[s + 1])
    xb, ub, Kb = (1 - w) * xi + w * xj, (1 - w) * ui + w * uj, (1 - w) * Ki + w * Kj
    d = ((xb - x) ** 2 * D_PRIME).sum(1)
    best = (d.min(), xb[d.argmin()], ub[d.argmin()], Kb[d.argmin()])
    p_c = np.clip(p, reg[row, 0].min(), reg[row, 1].max() - 1e-9)
    for t in np.flatnonzero(row & (a["kind"] != 0)):
        if reg[t, 0] <= p_c < reg[t, 1]:
            xs, us, K = lib.trajectory(t)
            d = ((xs - x) ** 2 * D_PRIME).sum(1)
            if d.min() < best[0]:
                best = (d.min(), xs[d.argmin()], us[d.argmin()], K[d.argmin()])
    return best


def test_blended_lookup_matches_brute_force(robot):
    lib = unchecked(synthetic(robot))
    rng = np.random.default_rng(2)
    for _ in range(300):
        x = rng.normal(size=4) * [0.1, 0.3, 1.0, 2.0]
        p, r = rng.uniform(-100, 100), rng.uniform(-0.1, 0.7)
        got = lib.lookup(x, p, r, blend=True)
        d, x_bar, u_bar, K_bar = brute_force_blend(lib, x, p, r)
        assert D_PRIME @ (got.x_bar - x) ** 2 == pytest.approx(d, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(got.x_bar, x_bar, atol=1e-12)
        np.testing.assert_allclose(got.u_bar, u_bar, atol=1e-12)
        np.testing.assert_allclose(got.K_bar, K_bar, atol=1e-12)
        i, j = got.pair
        assert got.traj == (j if got.weight > 0.5 else i)
        knot, x_k, _, K_k = lib.blended_knot(got.pair, got.weight, got.knot)
        assert knot == got.knot
        np.testing.assert_allclose(x_k, got.x_bar, atol=1e-12)
        np.testing.assert_allclose(K_k, got.K_bar, atol=1e-12)


def test_blend_at_a_library_push_is_that_trajectory(robot):
    lib = unchecked(synthetic(robot))
    x = np.array([0.01, 0.1, -0.2, 0.3])
    t = 12  # p = 23.5 N on the middle row
    p, r = lib.arrays["push"][t]
    got = lib.lookup(x, p, r, blend=True)
    assert got.pair == (t, t) and got.weight == 0.0 and got.traj == t
    plain = lib.lookup(x, p, r)
    assert got.knot == plain.knot
    np.testing.assert_array_equal(got.u_bar, plain.u_bar)


def test_blended_lookup_of_a_non_finite_push_is_a_library_knot(robot):
    """Beyond the row: its last (first) push; no push at all (nan): some trajectory's knot."""
    lib = unchecked(synthetic(robot))
    x = np.array([0.01, 0.1, -0.2, 0.3])
    for p, traj in ((np.inf, 13), (-np.inf, 7), (np.nan, None)):
        got = lib.lookup(x, p, 0.3, blend=True)
        assert got.pair == (got.traj, got.traj) and traj in (None, got.traj)
        assert np.all(np.isfinite(got.u_bar)) and np.all(np.isfinite(got.K_bar))


def test_blended_knot_clips_each_trajectory_to_its_end(robot):
    rng = np.random.default_rng(3)
    trajs = [
        (rng.normal(size=(n + 1, 4)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2, 4)))
        for n in (40, 60)
    ]
    lib = TrajectoryLibrary.from_arrays(
        robot,
        dict(
            TrajectoryLibrary.from_trajectories(
                robot, trajs, [(0.0, 0.3), (10.0, 0.3)], [(-5, 5, 0, 0.6), (5, 15, 0, 0.6)]
            ).arrays
        ),
    )
    knot, x, u, _ = lib.blended_knot((0, 1), 0.25, 50)
    assert knot == 50
    np.testing.assert_allclose(x, 0.75 * trajs[0][0][39] + 0.25 * trajs[1][0][50])
    np.testing.assert_allclose(u, 0.75 * trajs[0][1][39] + 0.25 * trajs[1][1][50])
    assert lib.blended_knot((0, 1), 0.25, 500)[0] == 59


def rollouts(robot, pushes, starts, knots=150):
    """Closed-loop LQR rollouts at each push from each start state."""
    from rt_balance.cost import Cost, lqr

    trajs = []
    for p, x0 in zip(pushes, starts, strict=True):
        law = lqr(robot, robot.equilibrium(p, robot.head), Cost.paper(robot))
        xs, us = [np.asarray(x0, dtype=float)], []
        for _ in range(knots):
            us.append(law.eq.u - law.K @ (xs[-1] - law.eq.x))
            xs.append(robot.step(xs[-1], us[-1], p, robot.head))
        trajs.append((np.array(xs), np.array(us), np.tile(law.K, (knots, 1, 1))))
    edges = np.concatenate(([-100.0], 0.5 * (pushes[1:] + pushes[:-1]), [100.0]))
    regions = [(edges[i], edges[i + 1], 0.0, robot.head) for i in range(len(pushes))]
    return TrajectoryLibrary.from_trajectories(
        robot, trajs, [(p, robot.head) for p in pushes], regions
    )


def test_a_blend_that_is_no_trajectory_of_the_robot_is_switched(robot):
    """Rollouts from rest blend; one from a 1.5 rad hip bend is too far from its neighbours."""
    pushes = np.array([0.0, 10.0, 20.0])
    rest, bent = np.zeros(4), np.array([0.3, -1.5, 0.0, 0.0])
    smooth = rollouts(robot, pushes, [rest, rest, rest])
    assert all(seg.split is None for seg in smooth._rows[0][1])
    jump = rollouts(robot, pushes, [rest, bent, rest])
    assert [seg.split for seg in jump._rows[0][1]] == [5.0, 15.0]
    x = jump.trajectory(1)[0][3]
    for p, t in ((4.0, 0), (6.0, 1), (14.0, 1), (16.0, 2)):
        got = jump.lookup(x, p, robot.head, blend=True)
        assert got.pair == (t, t) and got.weight == 0.0
        plain = jump.lookup(x, p, robot.head)
        assert (got.traj, got.knot) == (plain.traj, plain.knot)
    got = smooth.lookup(x, 4.0, robot.head, blend=True)
    assert got.pair == (0, 1) and got.weight == pytest.approx(0.4)


def test_default_library_blends_but_where_the_hip_bend_appears(robot):
    """Two pairs of the shipped library are split: 46.25/55 N at 0.353 m, 40/46.25 N at the head."""
    library = TrajectoryLibrary.default(robot)
    push = library.arrays["push"]
    split = {
        (float(push[seg.pair[0], 0]), float(push[seg.pair[1], 0]), float(push[seg.pair[0], 1]))
        for _, segments in library._rows
        for seg in segments
        if seg.split is not None
    }
    assert split == {(46.25, 55.0, 0.353), (40.0, 46.25, 0.653)}
    x = np.zeros(4)
    got = library.lookup(x, 39.33, 0.353, blend=True)
    assert push[list(got.pair), 0].tolist() == [30.0, 46.25]
    assert got.weight == pytest.approx((39.33 - 30.0) / 16.25)
    assert push[library.lookup(x, 51.0, 0.353, blend=True).traj, 0] == 46.25
    assert push[library.lookup(x, 51.5, 0.353, blend=True).traj, 0] == 55.0
    # The paper's 42 N at the head: the 40 N trajectory alone (see the store's docstring).
    got = library.lookup(x, 42.0, 0.653, blend=True)
    assert push[got.traj, 0] == 40.0 and got.pair == (got.traj, got.traj)


def test_a_switch_keeps_the_last_trajectory_within_its_band(robot):
    """At the head the 40/46.25 N pair switches at 42.5 N; a caller on one side stays on it
    while the push lies within the band beyond the switch, and the plain lookup ignores it."""
    library = TrajectoryLibrary.default(robot)
    push = library.arrays["push"]
    x, head = np.zeros(4), robot.head

    def side(p, keep=-1, band=0.0):
        return float(push[library.lookup(x, p, head, blend=True, keep=keep, band=band).traj, 0])

    low, high = (int(library.lookup(x, p, head, blend=True).traj) for p in (42.0, 43.0))
    assert (side(42.4), side(42.6)) == (40.0, 46.25)
    assert side(42.6, keep=low, band=3.0) == side(45.4, keep=low, band=3.0) == 40.0
    assert side(45.6, keep=low, band=3.0) == 46.25
    assert side(40.1, keep=high, band=3.0) == 46.25 and side(40.1, keep=high, band=2.0) == 40.0
    assert side(43.0, keep=high) == side(43.0, keep=low) == 46.25  # no band: the edge
    assert side(42.4, keep=low, band=3.0) == 40.0 and side(42.6, band=3.0) == 46.25
    lower = int(library.lookup(x, 37.0, head, blend=True).pair[0])  # 33.75 N: another pair
    assert side(42.6, keep=lower, band=3.0) == 46.25
    for keep in (-1, low, high, lower):  # no band: the lookup of old, whole
        got, old = library.lookup(x, 42.6, head, True, keep), library.lookup(x, 42.6, head, True)
        assert (got.traj, got.knot, got.pair, got.weight) == (
            old.traj,
            old.knot,
            old.pair,
            old.weight,
        )
        assert all(np.array_equal(a, b) for a, b in zip(got[2:5], old[2:5], strict=True))
    plain = library.lookup(x, 42.6, head, keep=low, band=3.0)
    assert push[plain.traj, 0] == push[library.lookup(x, 42.6, head).traj, 0]


def test_regions_choose_the_trajectory(robot):
    lib = synthetic(robot)
    assert set(lib.trajectory_for(0.0, 0.3)) == {10, 21, 22, 23}
    assert list(lib.trajectory_for(50.0, 0.6)) == [20]
    assert list(lib.trajectory_for(500.0, 0.6)) == [20]  # beyond the table: the nearest cell
    assert list(lib.trajectory_for(-50.0, 0.0)) == [0]


def test_nearest_uses_the_paper_weights(robot):
    lib = synthetic(robot)
    x0 = lib.arrays["x0"][5]
    p, r = lib.arrays["push"][5]
    assert lib.nearest(x0, p, r) == 5
    # r weighs 1000 per m^2, p 10 per N^2: a 0.3 m error outweighs a 5 N one.
    assert lib.nearest(x0, p + 5.0, r) == 5


def test_save_load_round_trip(robot, tmp_path):
    lib = synthetic(robot)
    path = lib.save(tmp_path / "lib.npz")
    back = TrajectoryLibrary.load(path, robot)
    assert back.settings == {"what": "synthetic"}
    for name in store.ARRAYS:
        np.testing.assert_array_equal(back.arrays[name], lib.arrays[name])
    x = np.array([0.01, 0.1, -0.2, 0.3])
    assert back.lookup(x, 20.0, 0.5).knot == lib.lookup(x, 20.0, 0.5).knot


def test_refuses_a_damaged_file(robot, tmp_path):
    path = synthetic(robot).save(tmp_path / "lib.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(LibraryFileError, match="damaged"):
        TrajectoryLibrary.load(path, robot)
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(LibraryFileError, match="damaged"):
        TrajectoryLibrary.load(path, robot)


def test_refuses_tampered_arrays(robot, tmp_path):
    lib = synthetic(robot)
    path = lib.save(tmp_path / "lib.npz")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["us"] = arrays["us"] + 1.0
    np.savez(path, **arrays)
    with pytest.raises(LibraryFileError, match="checksum"):
        TrajectoryLibrary.load(path, robot)


def test_refuses_another_model_and_schema(robot, tmp_path):
    path = synthetic(robot).save(tmp_path / "lib.npz")
    other = rb.Robot.paper(foot=rb.Foot(length=0.26))
    with pytest.raises(LibraryFileError, match="another robot model"):
        TrajectoryLibrary.load(path, other)
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    manifest = json.loads(str(arrays["manifest"]))
    manifest["schema"] = 99
    arrays["manifest"] = np.array(json.dumps(manifest))
    np.savez(path, **arrays)
    with pytest.raises(LibraryFileError, match="schema version 99"):
        TrajectoryLibrary.load(path, robot)
    with pytest.raises(LibraryFileError, match="not found"):
        TrajectoryLibrary.load(tmp_path / "missing.npz", robot)


def test_interrupted_write_leaves_the_old_file(robot, tmp_path, monkeypatch):
    path = synthetic(robot, seed=0).save(tmp_path / "lib.npz")
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(store.np, "savez", crash)
    with pytest.raises(KeyboardInterrupt):
        synthetic(robot, seed=1).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["lib.npz"]


def test_rejects_inconsistent_arrays(robot):
    lib = synthetic(robot)
    arrays = dict(lib.arrays)
    arrays["K"] = arrays["K"][:-1]
    with pytest.raises(LibraryFileError, match="shape"):
        TrajectoryLibrary.from_arrays(robot, arrays)


@pytest.mark.parametrize("blended", [False, True])
def test_lookup_is_fast(robot, blended):
    """A guard (the figure is in benchmarks/bench_library.py): 20 us goal, 5x headroom."""
    lib = unchecked(synthetic(robot, n_knots=300))
    x = np.array([0.01, 0.1, -0.2, 0.3])
    times = []
    for _ in range(2000):
        t0 = time.perf_counter()
        lib.lookup(x, 12.0, 0.4, blend=blended)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 100e-6


def test_plot_regions_writes_a_png(robot, tmp_path):
    from rt_balance.library.plot import plot_regions

    path = plot_regions(synthetic(robot), tmp_path / "fig2.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["fig2.png"]
