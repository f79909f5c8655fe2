import numpy as np
import pytest

from mps_opt.proposals import ProposalSet, build_proposal
from mps_opt.scene import initial_history

from .scenes import PED, VEH, Lane, make_scenario, straight


@pytest.fixture(scope="module")
def scene():
    sc = make_scenario([Lane(id=1, points=straight(-50, 200))],
                       [(0.0, 0.0, 0.0, 10.0, VEH), (5.0, 8.0, np.pi / 2, 1.5, PED)])
    return initial_history(sc, np.arange(2), 3)


def test_known_answer_straight_line(scene):
    ps = build_proposal("constant_velocity").propose(scene, 80, 4, np.random.default_rng(0))
    assert isinstance(ps, ProposalSet)
    assert ps.anchors.shape == (3, 4, 2, 80, 2) and ps.goals.shape == (3, 4, 2, 2)
    t = 0.1 * np.arange(1, 81)
    np.testing.assert_allclose(ps.anchors[1, 2, 0], np.stack([10 * t, 0 * t], -1), atol=1e-9)
    np.testing.assert_allclose(ps.anchors[0, 0, 1], np.stack([5 + 0 * t, 8 + 1.5 * t], -1), atol=1e-9)
    np.testing.assert_allclose(ps.goals, ps.anchors[..., -1, :])
    assert np.all(ps.log_prob == 0) and ps.valid.all()


def test_zero_noise_gives_identical_samples(scene):
    ps = build_proposal("constant_velocity").propose(scene, 30, 6, np.random.default_rng(1))
    assert np.ptp(ps.anchors, axis=1).max() == 0.0


def test_noise_spreads_and_is_deterministic(scene):
    m = build_proposal("constant_velocity", speed_noise=1.0, heading_noise=0.2)
    a = m.propose(scene, 80, 20, np.random.default_rng(3))
    b = m.propose(scene, 80, 20, np.random.default_rng(3))
    c = m.propose(scene, 80, 20, np.random.default_rng(4))
    np.testing.assert_array_equal(a.anchors, b.anchors)
    np.testing.assert_array_equal(a.log_prob, b.log_prob)
    assert not np.allclose(a.anchors, c.anchors)
    assert a.goals[..., 0, :].std(axis=1).min() > 0.5  # goals spread over samples
    assert np.all(np.isfinite(a.log_prob)) and a.log_prob.std() > 0


def test_negative_noise_rejected():
    with pytest.raises(Exception, match="noise"):
        build_proposal("constant_velocity", speed_noise=-1.0)
