import builtins
import sys

import numpy as np
import pytest

from mps_opt.data.agents import sim_agent_indices
from mps_opt.errors import BackendUnavailable, InputError
from mps_opt.scene import initial_history

torch = pytest.importorskip("torch")

from mps_opt.proposals import build_proposal  # noqa: E402
from mps_opt.proposals.learned import DEFAULT_CHECKPOINT, LearnedProposal  # noqa: E402
from mps_opt.proposals.learned.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from mps_opt.proposals.learned.features import FeatureConfig  # noqa: E402
from mps_opt.proposals.learned.model import ModelConfig  # noqa: E402
from mps_opt.proposals.learned.training import scenario_samples, train  # noqa: E402

SMALL = ModelConfig(d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, num_modes=3,
                    future_steps=40, features=FeatureConfig(num_neighbors=4, num_map=16))


@pytest.fixture(scope="module")
def trained(real_scenario, tmp_path_factory):
    torch.set_num_threads(1)
    samples = scenario_samples(real_scenario, (10, 30), future_steps=40, cfg=SMALL.features)
    samples = {k: v[:96] for k, v in samples.items()}
    model, losses = train(samples, SMALL, epochs=8, batch_size=32, lr=3e-3, seed=0)
    path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "small.pt", model, {"note": "test"})
    return model, losses, path


def test_training_loss_falls(trained):
    _, losses, _ = trained
    assert len(losses) == 8 and np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


def test_checkpoint_roundtrip_and_valid_proposals(trained, real_scenario):
    model, _, path = trained
    loaded, meta = load_checkpoint(path)
    assert meta == {"note": "test"} and loaded.cfg == model.cfg
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    prop = build_proposal("learned", checkpoint=str(path))
    h = initial_history(real_scenario, sim_agent_indices(real_scenario), 2)
    ps = prop.propose(h, 80, 16, np.random.default_rng(0))   # horizon past the model's 40 steps
    assert ps.anchors.shape == (2, 16, h.num_agents, 80, 2)
    assert np.isfinite(ps.anchors).all() and ps.valid.all()
    assert np.all(ps.log_prob <= 0) and np.isfinite(ps.log_prob).all()
    # Anchors start next to each agent (the model predicts in the agent's frame).
    assert np.median(np.linalg.norm(ps.anchors[:, :, :, 0] - h.xy[:, None, :, -1], axis=-1)) < 3.0
    again = prop.propose(h, 80, 16, np.random.default_rng(0))
    np.testing.assert_array_equal(ps.anchors, again.anchors)
    # Same-model predictions from the original and the reloaded weights agree.
    a = LearnedProposal(model=model).predict(h)[0]
    b = LearnedProposal(model=loaded).predict(h)[0]
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_bad_checkpoints(tmp_path):
    with pytest.raises(InputError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": 1}, other)
    with pytest.raises(InputError, match="mps-opt-proposal"):
        load_checkpoint(other)


def test_bundled_checkpoint(real_scenario):
    if not DEFAULT_CHECKPOINT.exists():
        pytest.skip("no bundled checkpoint")
    assert DEFAULT_CHECKPOINT.stat().st_size < 5e6
    prop = build_proposal("learned")
    h = initial_history(real_scenario, sim_agent_indices(real_scenario), 1)
    ps = prop.propose(h, 80, 8, np.random.default_rng(0))
    assert np.isfinite(ps.anchors).all()


def test_without_torch_raises_backend_unavailable(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    with pytest.raises(BackendUnavailable, match=r"pip install mps-opt\[torch\]"):
        build_proposal("learned")
