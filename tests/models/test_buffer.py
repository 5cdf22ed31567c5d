import numpy as np
import pytest

from mbplan.buffer import ReplayBuffer


def filled(n=10, capacity=100, seed=0):
    buf = ReplayBuffer(3, 1, capacity=capacity, seed=seed)
    rng = np.random.default_rng(1)
    for i in range(n):
        buf.add(rng.normal(size=3), rng.normal(size=1), rng.normal(size=3), float(i), i % 4 == 0, i % 5 == 0)
    return buf


def test_ring_keeps_the_newest():
    buf = filled(n=12, capacity=8)
    assert len(buf) == 8
    np.testing.assert_array_equal(buf.get().reward, np.arange(4, 12, dtype=np.float32))


@pytest.mark.parametrize("n", [5, 8, 13])  # part full, just full, wrapped round
def test_positions_count_from_the_oldest_whatever_the_fill(n):
    buf = filled(n=n, capacity=8)
    rewards = buf.get().reward  # oldest first
    idx = np.array([0, len(buf) - 1, 2, -1, -len(buf)])
    np.testing.assert_array_equal(buf.get(idx).reward, rewards[idx])
    with pytest.raises(IndexError, match="positions"):
        buf.get(np.array([len(buf)]))
    with pytest.raises(IndexError, match="positions"):
        buf.get(np.array([-len(buf) - 1]))


def test_seeded_sampling_and_bootstraps():
    a, b = filled(seed=3), filled(seed=3)
    np.testing.assert_array_equal(a.sample(5).obs, b.sample(5).obs)
    idx = a.bootstrap_indices(4)
    assert idx.shape == (4, 10) and idx.min() >= 0 and idx.max() < 10
    assert len({tuple(r) for r in idx}) == 4  # members see different resamples


@pytest.mark.parametrize("m", [13, 243, 256])  # MBPO's real and model shares of a batch, odd and even
def test_one_draw_of_g_batches_equals_g_draws(m):
    # MBPO samples its G batches of an env step at once; that is the same sampling only
    # because the generator yields the same indices either way
    a, b = filled(n=50, seed=4), filled(n=50, seed=4)
    at_once = a.sample(20 * m).reward
    one_by_one = np.concatenate([b.sample(m).reward for _ in range(20)])
    np.testing.assert_array_equal(at_once, one_by_one)


def test_save_load_round_trips_exactly(tmp_path):
    buf = filled(n=12, capacity=8)
    buf.sample(3)  # advance the RNG
    path = buf.save(tmp_path / "buf.npz")
    back = ReplayBuffer.load(path)
    for field in ("obs", "action", "next_obs", "reward", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(back.get(), field), getattr(buf.get(), field))
    assert back.capacity == 8 and len(back) == 8
    np.testing.assert_array_equal(back.sample(4).obs, buf.sample(4).obs)  # same RNG state
    back.add(np.zeros(3), np.zeros(1), np.zeros(3), 99.0)
    assert back.get().reward[-1] == 99.0


def test_bad_transitions_are_refused_with_a_named_error():
    buf = ReplayBuffer(3, 1)
    with pytest.raises(ValueError, match="obs holds NaN"):
        buf.add([np.nan, 0, 0], [0.0], [0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="reward holds NaN or inf"):
        buf.add([0, 0, 0], [0.0], [0, 0, 0], float("inf"))
    with pytest.raises(ValueError, match="'next_obs' has shape"):
        buf.add([0, 0, 0], [0.0], [0, 0], 0.0)
    assert len(buf) == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)


def test_apply_maps_every_field_of_one_or_more_batches():
    a, b = filled(n=6).get(), filled(n=6, seed=1).get()
    head = a.apply(lambda x: x[:2])
    assert len(head) == 2 and head.truncated.shape == (2,)
    both = a.apply(lambda x, y: np.concatenate([x, y]), b)
    np.testing.assert_array_equal(both.next_obs, np.concatenate([a.next_obs, b.next_obs]))
    np.testing.assert_array_equal(both.terminated, np.concatenate([a.terminated, b.terminated]))


def test_buffer_edges_the_mutation_run_of_buffer_py_found_untested():
    # the smallest buffers the constructor admits, and the first ones it refuses
    ReplayBuffer(1, 0, 1)
    for bad in ((0, 1, 4), (2, -1, 4), (2, 1, 0)):
        with pytest.raises(ValueError, match="need obs_dim >= 1, action_dim >= 0, capacity >= 1"):
            ReplayBuffer(*bad)
    # one transition at a time through a capacity that is not a power of two, with a
    # two-dimensional action: the ring keeps the newest in order, and `terminated`
    # defaults to False
    buf = ReplayBuffer(3, 2, capacity=3, seed=0)
    for i in range(5):
        buf.add(np.full(3, i), [i, -i], np.full(3, i + 1), float(i))
    got = buf.get()
    np.testing.assert_array_equal(got.reward, [2, 3, 4])
    np.testing.assert_array_equal(got.action, [[2, -2], [3, -3], [4, -4]])
    assert not got.terminated.any() and not got.truncated.any()
    # a part-filled buffer holds exactly what was added, in order (the first slot first)
    np.testing.assert_array_equal(filled(n=3, capacity=8).get().reward, [0, 1, 2])

    def rows(start, n):
        r = np.arange(start, start + n, dtype=np.float32)
        return r[:, None], r[:, None], r[:, None], r, np.zeros(n, bool), np.zeros(n, bool)

    # a batch after a single transition lands after it
    mixed = ReplayBuffer(1, 1, capacity=5)
    mixed.add([0.0], [0.0], [0.0], 0.0)
    mixed.add_batch(*rows(1, 3))
    np.testing.assert_array_equal(mixed.get().reward, [0, 1, 2, 3])
    # a batch more than twice the capacity keeps its newest rows, oldest first
    big = ReplayBuffer(1, 1, capacity=3)
    big.add_batch(*rows(0, 7))
    np.testing.assert_array_equal(big.get().reward, [4, 5, 6])
    with pytest.raises(IndexError, match="positions"):
        big.get(np.array([len(big) + 1]))
    assert ReplayBuffer(1, 1).capacity == 1_000_000  # the default, Stable-Baselines3's
    # a field too wide is refused by name, as one too narrow is
    with pytest.raises(ValueError, match="'obs' has shape"):
        buf.add(np.zeros(4), [0, 0], np.zeros(3), 0.0)
    # sampling and bootstraps from an empty buffer say so
    empty = ReplayBuffer(2, 1)
    with pytest.raises(ValueError, match="cannot sample from an empty buffer"):
        empty.sample(1)
    with pytest.raises(ValueError, match="cannot bootstrap an empty buffer"):
        empty.bootstrap_indices(2)


def test_load_never_unpickles(tmp_path):
    path = filled(n=3).save(tmp_path / "buf.npz")
    with np.load(path) as z:
        fields = dict(z)
    fields["obs"] = np.array([object()] * 3, dtype=object)  # what a crafted file could carry
    np.savez(tmp_path / "evil.npz", **fields)
    with pytest.raises(ValueError, match="allow_pickle"):
        ReplayBuffer.load(tmp_path / "evil.npz")


def test_sampling_and_bootstraps_draw_every_position_uniformly():
    buf = ReplayBuffer(1, 1, capacity=8, seed=0)
    for i in range(4):
        buf.add([i], [0.0], [i], float(i))
    counts = np.bincount(buf.sample(40_000).reward.astype(int), minlength=4) / 40_000
    np.testing.assert_allclose(counts, 0.25, atol=0.01)  # the newest drawn as often as the others
    boot = buf.bootstrap_indices(5, size=2_000)
    assert boot.shape == (5, 2_000) and boot.min() == 0 and boot.max() == 3
    np.testing.assert_allclose(np.bincount(boot.ravel(), minlength=4) / boot.size, 0.25, atol=0.015)
