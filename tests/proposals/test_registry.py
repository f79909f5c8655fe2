import numpy as np
import pytest

from mps_opt.errors import BackendUnavailable, ConfigError
from mps_opt.proposals import ProposalSet, available_proposals, build_proposal
from mps_opt.scene import initial_history

from .scenes import VEH, Lane, make_scenario, straight


class StandStill:
    """A user plug-in: every agent stays where it is, with a configurable log-prob."""

    name = "stand_still"

    def __init__(self, score: float = -1.0):
        self.score = score

    def propose(self, history, horizon, num_samples, rng):
        K, N = history.num_rollouts, history.num_agents
        xy = history.xy[:, None, :, -1]
        anchors = np.broadcast_to(xy[:, :, :, None], (K, num_samples, N, horizon, 2)).copy()
        return ProposalSet(anchors=anchors, goals=anchors[..., -1, :].copy(),
                           log_prob=np.full((K, num_samples), self.score),
                           valid=np.ones((K, num_samples, N), dtype=bool))


class NoPropose:
    pass


def test_builtins_listed():
    assert set(available_proposals()) == {"constant_velocity", "lane_graph", "idm", "learned"}


def test_plugin_loaded_by_import_path_and_used():
    model = build_proposal(f"{__name__}:StandStill", score=-2.5)
    assert isinstance(model, StandStill) and model.score == -2.5
    sc = make_scenario([Lane(id=1, points=straight(0, 100))], [(3.0, 0.0, 0.0, 5.0, VEH)])
    ps = model.propose(initial_history(sc, np.arange(1), 2), 10, 4, np.random.default_rng(0))
    assert ps.anchors.shape == (2, 4, 1, 10, 2)
    np.testing.assert_allclose(ps.anchors[..., 0], 3.0)
    np.testing.assert_allclose(ps.log_prob, -2.5)


@pytest.mark.parametrize("path, words", [
    ("no_such_pkg_xyz.models:Foo", ["no_such_pkg_xyz.models", "not found"]),
    ("mps_opt.proposals.base:Missing", ["mps_opt.proposals.base", "no attribute", "Missing"]),
    (f"{__name__}:NoPropose", ["NoPropose", "no propose"]),
    ("mps_opt.proposals.base:", ["package.module:ClassName"]),
])
def test_bad_plugin_paths_give_clear_errors(path, words):
    with pytest.raises(ConfigError) as e:
        build_proposal(path)
    for w in words:
        assert w in str(e.value)


def test_unknown_name_and_bad_options():
    with pytest.raises(BackendUnavailable, match="available: constant_velocity"):
        build_proposal("mtr_large")
    with pytest.raises(ConfigError, match="bad options"):
        build_proposal("lane_graph", no_such_option=1)
    with pytest.raises(ConfigError, match="bad options"):
        build_proposal(f"{__name__}:StandStill", colour="red")
