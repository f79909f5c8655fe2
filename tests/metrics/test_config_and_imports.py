"""Our YAML configs hold the official numbers, and mps_opt.metrics never imports TensorFlow."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mps_opt.metrics import CONFIGS, load_config
from mps_opt.errors import ConfigError

TEXTPROTO = {"2024": "challenge_2024_config.textproto",
             "2024_pip167": "challenge_2024_config.textproto",
             "2025": "challenge_2025_sim_agents_config.textproto"}


def _official_config(filename):
    pb2 = pytest.importorskip("waymo_open_dataset.protos.sim_agents_metrics_pb2")
    from google.protobuf import text_format

    path = Path(pb2.__file__).parents[1] / "wdl_limited" / "sim_agents_metrics" / filename
    cfg = pb2.SimAgentMetricsConfig()
    text_format.Parse(path.read_text(), cfg)
    return cfg


@pytest.mark.parametrize("name", CONFIGS)
def test_yaml_equals_official_textproto(name):
    ours = load_config(name)
    official = _official_config(TEXTPROTO[name])
    for feat, spec in ours.features.items():
        o = getattr(official, feat)
        assert spec.weight == pytest.approx(o.metametric_weight, abs=1e-7), feat
        if spec.histogram is not None:
            assert o.WhichOneof("estimator") == "histogram", feat
            h = o.histogram
            assert (spec.histogram.min_val, spec.histogram.max_val, spec.histogram.num_bins) \
                == pytest.approx((h.min_val, h.max_val, h.num_bins), abs=1e-6), feat
            assert spec.histogram.pseudocount == pytest.approx(
                h.additive_smoothing_pseudocount, abs=1e-7)
            assert spec.independent_timesteps == o.independent_timesteps, feat
        else:
            assert o.WhichOneof("estimator") == "bernoulli", feat
            assert spec.bernoulli_pseudocount == pytest.approx(
                o.bernoulli.additive_smoothing_pseudocount, abs=1e-7)
    # 1.6.4 knows no traffic-light feature (its copy of the 2024 config has none).
    assert ("traffic_light_violation" in ours.features) == (name != "2024")


def test_version_switches():
    assert not load_config("2024").ttc_vehicles_only
    assert load_config("2024_pip167").ttc_vehicles_only and load_config("2025").ttc_vehicles_only


def test_unknown_config_is_a_clear_error():
    with pytest.raises(ConfigError, match="unknown metrics config"):
        load_config("2023")


def test_no_tensorflow_at_import_or_run_time():
    code = (
        "import sys\n"
        "from mps_opt.data import load_scenario\n"
        "from mps_opt.metrics import compute_metrics, synthetic\n"
        "s = load_scenario()\n"
        "r = synthetic.constant_velocity_rollouts(s, num_rollouts=2)\n"
        "m = compute_metrics(s, r, '2025')\n"
        "assert 0 < m['metametric'] < 1, m\n"
        "bad = [k for k in sys.modules if k.split('.')[0] in ('tensorflow', 'tensorflow_probability')]\n"
        "assert not bad, bad[:5]\n"
        "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
