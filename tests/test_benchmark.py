"""The benchmark machinery (trial sets, resumable results, reports) and a reduced regression run."""

import csv
import json
import os
import time

import numpy as np
import torch
import pytest

pytest.importorskip("pybullet")

from pixelai.benchmark import BenchmarkConfig, TrialConfig, TrialSet, build_trial_set, load_or_build  # noqa: E402
from pixelai.benchmark.trials import perturb  # noqa: E402
from pixelai.constants import JOINT_LIMITS, JOINT_NAMES  # noqa: E402

LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])


@pytest.fixture(scope="module")
def trial_set():
    return build_trial_set(TrialConfig(n_cores=5, tests_per_core=3, seed=11))


def test_trial_levels(trial_set):
    ts = trial_set
    assert ts.cores.shape == (5, 4) and ts.core_images.shape == (5, 1, 56, 80)
    d1 = np.degrees(np.abs(ts.starts[1] - ts.cores[:, None]))
    assert np.all((d1 > 0).sum(axis=2) == 1)  # one joint moved
    assert np.all((d1.max(axis=2) >= 5 - 1e-9) & (d1.max(axis=2) <= 10 + 1e-9))
    d2 = np.degrees(np.abs(ts.starts[2] - ts.cores[:, None]))
    assert np.all((d2 >= 5 - 1e-9) & (d2 <= 10 + 1e-9))  # all four moved
    for i in range(5):
        assert i not in ts.start_core[i]
        assert np.array_equal(ts.starts[3][i], ts.cores[ts.start_core[i]])
        assert len(set(ts.start_core[i])) == 3  # different cores
    for lvl in (1, 2, 3):
        assert np.all(ts.starts[lvl] >= LOWER) and np.all(ts.starts[lvl] <= UPPER)


def test_cores_are_in_view(trial_set):
    from renderers.nao_world import NaoWorld

    with NaoWorld() as w:
        for q in trial_set.cores:
            w.reset(q)
            assert w.arm_coverage() > 0.04


def test_starts_that_show_too_little_of_the_arm_are_drawn_again():
    from renderers.nao_world import NaoWorld

    kw = dict(n_cores=6, tests_per_core=4, seed=3)
    plain = build_trial_set(TrialConfig(**kw, min_start_coverage=0.0))
    strict = build_trial_set(TrialConfig(**kw, min_start_coverage=0.04))  # the cores' own bar: many redraws
    assert np.array_equal(strict.cores, plain.cores) and np.array_equal(strict.starts[3], plain.starts[3])
    redrawn = 0
    with NaoWorld() as w:
        for lvl in (1, 2):
            for i, k in np.ndindex(6, 4):
                w.reset(plain.starts[lvl][i, k])
                kept = w.arm_coverage() >= 0.04
                w.reset(strict.starts[lvl][i, k])
                assert w.arm_coverage() >= 0.04
                assert np.array_equal(strict.starts[lvl][i, k], plain.starts[lvl][i, k]) == kept
                redrawn += not kept
    assert redrawn > 0  # the rule was exercised
    d1 = np.degrees(np.abs(strict.starts[1] - strict.cores[:, None]))  # a redraw is still a test of its level
    assert np.all((d1 > 0).sum(axis=2) == 1) and np.all((d1.max(axis=2) >= 5 - 1e-9) & (d1.max(axis=2) <= 10 + 1e-9))
    d2 = np.degrees(np.abs(strict.starts[2] - strict.cores[:, None]))
    assert np.all((d2 >= 5 - 1e-9) & (d2 <= 10 + 1e-9))
    with pytest.raises(ValueError, match="min_start_coverage"):
        TrialConfig(min_start_coverage=0.05)


def test_trial_sets_saved_before_the_start_rule_load_with_it_off(trial_set, tmp_path):
    path = trial_set.save(tmp_path / "t.npz")
    with np.load(path) as f:
        arrays = dict(f)
    config = json.loads(str(arrays["config"]))
    del config["min_start_coverage"]
    arrays["config"] = np.array(json.dumps(config))
    np.savez(path, **arrays)
    assert TrialSet.load(path).config.min_start_coverage == 0.0


def test_perturbation_flips_sign_at_a_limit():
    core = np.array([0.0, 0.0, 0.0, JOINT_LIMITS["LElbowRoll"][1] - 0.01])
    for seed in range(20):
        q = perturb(core, [3], np.random.default_rng(seed), 5, 10)
        assert q[3] < core[3] - np.radians(5) + 1e-9


def test_trial_set_round_trip_and_mismatch(trial_set, tmp_path):
    path = trial_set.save(tmp_path / "t.npz")
    back = TrialSet.load(path)
    assert back.config == trial_set.config
    assert all(np.array_equal(back.starts[k], trial_set.starts[k]) for k in (1, 2, 3))
    assert np.array_equal(back.core_images, trial_set.core_images)
    assert load_or_build(path, trial_set.config).config == trial_set.config
    with pytest.raises(ValueError, match="built with"):
        load_or_build(path, TrialConfig(n_cores=6, tests_per_core=3, seed=11))


def test_same_seed_same_trials(trial_set):
    again = build_trial_set(TrialConfig(n_cores=5, tests_per_core=3, seed=11))
    assert np.array_equal(again.cores, trial_set.cores) and np.array_equal(again.core_images, trial_set.core_images)


def test_config_is_validated():
    with pytest.raises(ValueError, match="tasks"):
        BenchmarkConfig(tasks=("dance",))
    with pytest.raises(ValueError, match="levels"):
        BenchmarkConfig(levels=(4,))
    for twice in (dict(models=("decoder", "decoder")), dict(tasks=("action", "action")), dict(levels=(1, 2, 1))):
        with pytest.raises(ValueError, match="each of the .* once"):
            BenchmarkConfig(**twice)
    with pytest.raises(ValueError, match="only with method 'newton'"):
        BenchmarkConfig(method="gradient", jacobian_tol=0.01)
    with pytest.raises(ValueError, match="action_ridge only with method 'newton'"):
        BenchmarkConfig(method="gradient", action_ridge=0.01)
    with pytest.raises(ValueError, match="action_ridge >= 0"):
        BenchmarkConfig(action_ridge=-1.0)
    with pytest.raises(ValueError, match="action_trust_window only with method 'newton' and action_error 'goal'"):
        BenchmarkConfig(action_error="prediction", action_trust_window=10)
    with pytest.raises(ValueError, match="action_trust_window an int"):
        BenchmarkConfig(action_trust_window=-5)
    assert BenchmarkConfig().action_trust_window == 10  # the default, recorded resolved
    assert BenchmarkConfig(method="gradient").action_trust_window == 0
    assert BenchmarkConfig(action_error="prediction").to_json()["action_trust_window"] == 0
    with pytest.raises(ValueError, match="action_blur only with action_error 'goal'"):
        BenchmarkConfig(action_error="prediction", action_blur=2.0)
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="action_blur >= 0"):
            BenchmarkConfig(action_blur=bad)
    assert BenchmarkConfig(action_blur=2).to_json()["action_blur"] == 2.0
    # the defaults, recorded resolved: the action blur off, the hold at limits with newton and goal only
    default = BenchmarkConfig()
    assert (default.action_blur, default.action_blur_when_still, default.action_blur_above) == (0.0, 0, 0.0)
    assert default.action_limit_tol == 0.002
    assert BenchmarkConfig(method="gradient").action_limit_tol == BenchmarkConfig(action_error="prediction").to_json()[
        "action_limit_tol"] == 0.0
    with pytest.raises(ValueError, match="action_blur_above only with action_blur_when_still > 0"):
        BenchmarkConfig(action_blur=8.0, action_blur_above=4e-4)
    for bad in (-1e-4, float("nan"), True):
        with pytest.raises(ValueError, match="action_blur_above >= 0"):
            BenchmarkConfig(action_blur=8.0, action_blur_when_still=20, action_blur_above=bad)
    with pytest.raises(ValueError, match="action_blur_when_still only with action_blur > 0"):
        BenchmarkConfig(action_blur_when_still=20)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="action_blur_when_still an int >= 0"):
            BenchmarkConfig(action_blur=8.0, action_blur_when_still=bad)
    for bad in (-1e-3, float("inf"), True):
        with pytest.raises(ValueError, match="action_limit_tol >= 0"):
            BenchmarkConfig(action_limit_tol=bad)
    with pytest.raises(ValueError, match="action_limit_tol only with method 'newton' and action_error 'goal'"):
        BenchmarkConfig(action_error="prediction", action_limit_tol=1e-3)
    # the efference copy, recorded resolved: on with newton and goal, off otherwise; only with goal
    assert default.efference_copy is True and default.to_json()["efference_copy"] is True
    assert BenchmarkConfig(method="gradient").efference_copy is False
    assert BenchmarkConfig(action_error="prediction").efference_copy is False
    assert BenchmarkConfig(efference_copy=False).efference_copy is False
    with pytest.raises(ValueError, match="efference_copy a bool"):
        BenchmarkConfig(efference_copy=1)
    with pytest.raises(ValueError, match="efference_copy only with action_error 'goal'"):
        BenchmarkConfig(action_error="prediction", efference_copy=True)
    # re-perception when still: an int of steps below the patience, so a still trial re-perceives before it stops
    assert BenchmarkConfig(action_reperceive=20).to_json()["action_reperceive"] == 20
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="action_reperceive an int >= 0"):
            BenchmarkConfig(action_reperceive=bad)
    with pytest.raises(ValueError, match="action_reperceive below action_patience"):
        BenchmarkConfig(action_reperceive=30)
    assert BenchmarkConfig(action_reperceive=30, action_patience=40).action_reperceive == 30
    assert default.action_reperceive == 20 and BenchmarkConfig(action_patience=12).action_reperceive == 8
    assert BenchmarkConfig(method="gradient").action_reperceive == BenchmarkConfig(
        action_error="prediction").to_json()["action_reperceive"] == 0
    with pytest.raises(ValueError, match="noise_streams 'trial' or 'chunk'"):
        BenchmarkConfig(noise_streams="frame")
    with pytest.raises(ValueError, match="patience an int >= 1"):
        BenchmarkConfig(action_patience=0)
    for bad in (-1.0, float("inf"), True, (("decoder", -2.0),)):
        with pytest.raises(ValueError, match="perception_blur >= 0"):
            BenchmarkConfig(perception_blur=bad)
    with pytest.raises(ValueError, match="pairs"):
        BenchmarkConfig(perception_blur=(("decodr", 2.0),))
    # the default, recorded resolved: 2 px for the decoder, off for the others
    assert BenchmarkConfig().perception_blur == (("decoder", 2.0),)
    assert BenchmarkConfig(models=("silhouette",)).to_json()["perception_blur"] == []
    assert BenchmarkConfig(perception_blur=1.5).perception_blur == (("decoder", 1.5), ("silhouette", 1.5))
    cfg = BenchmarkConfig(perception_blur=(("silhouette", 3), ("decoder", 0)))
    assert cfg.perception_blur == (("silhouette", 3.0),) and cfg.perception_blur_for("decoder") == 0.0
    assert cfg.perception_blur_for("silhouette") == 3.0 and BenchmarkConfig(perception_blur=0).perception_blur == ()
    with pytest.raises(ValueError, match="stall_tol"):
        BenchmarkConfig(action_stall_window=100, action_stall_tol=2.0)
    with pytest.raises(ValueError, match="model options"):
        BenchmarkConfig(models=("silhouette",), model_options=(("decoder", "path", "x.pt"),))


def test_coarse_blur_defaults_to_the_shaded_silhouette_and_parses_from_the_command_line():
    from pixelai.benchmark.cli import add_benchmark_parser, config_from_args

    assert BenchmarkConfig(models=("decoder", "shaded")).perception_coarse_blur == (("shaded", 2.0),)
    assert BenchmarkConfig().to_json()["perception_coarse_blur"] == []  # the decoder and the silhouette: off
    cfg = BenchmarkConfig(models=("decoder", "shaded"), perception_coarse_blur=(("decoder", 3), ("shaded", 0)))
    assert cfg.coarse_blur_for("decoder") == 3.0 and cfg.coarse_blur_for("shaded") == 0.0
    with pytest.raises(ValueError, match="perception_coarse_blur >= 0"):
        BenchmarkConfig(perception_coarse_blur=-1.0)
    import argparse

    parser = argparse.ArgumentParser()
    add_benchmark_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["benchmark", "--models", "shaded", "--perception-coarse-blur", "0"])
    assert config_from_args(args).perception_coarse_blur == ()
    args = parser.parse_args(["benchmark", "--models", "shaded", "--perception-coarse-blur", "shaded=x"])
    with pytest.raises(SystemExit, match="--perception-coarse-blur PIXELS or MODEL=PIXELS"):
        config_from_args(args)


def test_robust_scale_is_off_by_default_validated_and_reaches_perception():
    import torch

    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_perception
    from pixelai.cli import build_parser
    from pixelai.benchmark.cli import config_from_args
    from pixelai.perception import perceive
    from tests.toy_models import SmoothModel

    assert BenchmarkConfig().perception_robust_scale == () and BenchmarkConfig().robust_scale_for("decoder") is None
    cfg = BenchmarkConfig(perception_robust_scale=(("silhouette", 0.2),))
    assert cfg.robust_scale_for("silhouette") == 0.2 and cfg.robust_scale_for("decoder") is None
    with pytest.raises(ValueError, match="perception_robust_scale >= 0"):
        BenchmarkConfig(perception_robust_scale=-0.1)
    with pytest.raises(ValueError, match="perception_robust_scale only with method 'newton'"):
        BenchmarkConfig(perception_robust_scale=0.1, method="gradient")
    cfg = config_from_args(build_parser().parse_args(["benchmark", "--perception-robust-scale", "decoder=0.3"]))
    assert cfg.perception_robust_scale == (("decoder", 0.3),) and cfg.to_json()["perception_robust_scale"] == [["decoder", 0.3]]
    with pytest.raises(SystemExit, match="--perception-robust-scale C or MODEL=C"):
        config_from_args(build_parser().parse_args(["benchmark", "--perception-robust-scale", "decoder=x"]))

    model = SmoothModel(image_shape=(12, 16), seed=3).float().eval()
    truth = np.array([[0.1, -0.05], [0.05, 0.1]])
    with torch.no_grad():
        images = model(torch.tensor(truth, dtype=torch.float32)).numpy()
    images[:, :, :2, :3] = np.clip(images[:, :, :2, :3] + 0.4, 0, 1)  # pixels the model cannot draw
    params = benchmark_params("decoder", "perception", 1)
    res = run_perception(model, images, truth + 0.1, truth, params, 200, method="newton", robust_scale=0.05)
    direct = perceive(model, torch.tensor(images), torch.tensor(truth + 0.1, dtype=torch.float32), params, 200,
                      early_exit=True, method="newton", robust_scale=0.05)
    gauss = run_perception(model, images, truth + 0.1, truth, params, 200, method="newton")
    assert np.allclose(res["mu"], direct.mu.double().numpy())
    assert np.abs(res["mu"] - gauss["mu"]).max() > 1e-3
    assert np.abs(res["mu"] - truth).max() < np.abs(gauss["mu"] - truth).max()
    coarse = run_perception(model, images, truth + 0.1, truth, params, 200, method="newton", robust_scale=0.05,
                            coarse_blur=1.0)
    first = perceive(model, torch.tensor(images), torch.tensor(truth + 0.1, dtype=torch.float32), params, 200,
                     early_exit=True, method="newton", robust_scale=0.05, error_blur=1.0)
    fine = perceive(model, torch.tensor(images), first.mu, params, 200, early_exit=True, method="newton",
                    robust_scale=0.05)
    assert np.allclose(coarse["mu"], fine.mu.double().numpy())
    candidates = torch.tensor([[0.3, 0.3], [-0.3, -0.3], [0.3, -0.3]], dtype=torch.float32)
    multi = run_perception(model, images, truth + 0.1, truth, params, 200, method="newton", robust_scale=0.05,
                           starts=2, candidates=candidates, separation=0.05)
    from pixelai.multi_start import visual_error

    kept = visual_error(model, torch.tensor(images), torch.tensor(multi["mu"], dtype=torch.float32),
                        robust_scale=0.05)
    single = visual_error(model, torch.tensor(images), torch.tensor(res["mu"], dtype=torch.float32),
                          robust_scale=0.05)
    assert (kept <= single + 1e-7).all()  # the trial's own start is among the two, kept by the Cauchy cost


def test_multi_start_and_goal_inference_are_validated_and_parse_from_the_command_line():
    from pixelai.benchmark.run import candidate_seed
    from pixelai.cli import build_parser
    from pixelai.benchmark.cli import config_from_args

    assert BenchmarkConfig().perception_starts == 1  # the paper's perception by default
    for bad in (0, True, 1002):
        with pytest.raises(ValueError, match="perception_starts an int in"):
            BenchmarkConfig(perception_starts=bad)
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="perception_candidates an int >= 1"):
            BenchmarkConfig(perception_candidates=bad)
    with pytest.raises(ValueError, match="perception_start_separation >= 0"):
        BenchmarkConfig(perception_start_separation=float("nan"))
    for bad in (-1, (1, 4), (1, 1, -1), (1, 1, 1002)):
        with pytest.raises(ValueError, match="action_goal_inference an int in"):
            BenchmarkConfig(action_goal_inference=bad)
    with pytest.raises(ValueError, match="perception_starts an int in"):
        BenchmarkConfig(perception_starts=(1, 0, 4))
    per_level = BenchmarkConfig(perception_starts=[1, 1, 4], action_goal_inference=(0, 1, 4))
    assert [per_level.starts_for(lvl) for lvl in (1, 2, 3)] == [1, 1, 4]
    assert [per_level.goal_inference_for(lvl) for lvl in (1, 2, 3)] == [0, 1, 4]
    assert per_level.to_json()["perception_starts"] == [1, 1, 4]
    assert BenchmarkConfig(perception_starts=4).starts_for(2) == 4
    with pytest.raises(ValueError, match="action_goal_inference only with method 'newton' and action_error 'goal'"):
        BenchmarkConfig(action_goal_inference=4, action_error="prediction")
    with pytest.raises(ValueError, match="action_goal_tol >= 0"):
        BenchmarkConfig(action_goal_tol=-0.1)
    args = build_parser().parse_args(["benchmark", "--perception-starts", "4", "--perception-candidates", "300",
                                      "--perception-start-separation", "0.1", "--action-goal-inference", "3",
                                      "--action-goal-tol", "0.1"])
    cfg = config_from_args(args)
    assert (cfg.perception_starts, cfg.perception_candidates, cfg.perception_start_separation) == (4, 300, 0.1)
    assert (cfg.action_goal_inference, cfg.action_goal_tol) == (3, 0.1)
    per_level = config_from_args(build_parser().parse_args(["benchmark", "--perception-starts", "1,1,4",
                                                            "--action-goal-inference", "1,1,4"]))
    assert per_level.perception_starts == per_level.action_goal_inference == (1, 1, 4)
    for bad in ("1,x,4", "1_0", " 4", "1,,4"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["benchmark", "--perception-starts", bad])
    args = build_parser().parse_args(["benchmark", "--perception-starts", "1,4"])
    with pytest.raises(SystemExit, match="error: Expected perception_starts an int in .* one per level; got"):
        args.func(args)
    assert candidate_seed(cfg) == candidate_seed(BenchmarkConfig())  # from the trial seed alone
    assert candidate_seed(BenchmarkConfig(trials=TrialConfig(seed=1))) != candidate_seed(cfg)


def test_local_start_candidates_come_per_trial_from_the_trial_seed():
    from pixelai.benchmark.run import start_candidates
    from pixelai.cli import build_parser
    from pixelai.benchmark.cli import config_from_args

    with pytest.raises(ValueError, match="perception_start_spread >= 0"):
        BenchmarkConfig(perception_start_spread=-0.1)
    cfg = config_from_args(build_parser().parse_args(["benchmark", "--perception-starts", "2", "--perception-candidates",
                                                      "16", "--perception-start-spread", "0.08"]))
    assert cfg.perception_start_spread == 0.08 and cfg.to_json()["perception_start_spread"] == 0.08
    starts = np.array([[0.5, 0.1, 0.2, -0.6], [0.4, 0.0, -0.1, -0.8], [0.6, 0.2, 0.0, -0.5]])
    both = start_candidates(cfg, 1, [4, 7, 9], starts)
    assert both.shape == (3, 16, 4)
    assert torch.equal(start_candidates(cfg, 1, [7], starts[1:2])[0], both[1])  # the chunking does not matter
    assert not torch.equal(start_candidates(cfg, 2, [7], starts[1:2])[0], both[1])  # each level its own stream
    assert start_candidates(BenchmarkConfig(perception_candidates=16), 1, [4], starts[:1]).shape == (16, 4)


def test_coarse_to_fine_perception_settles_through_each_blur_in_turn():
    import torch

    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_perception
    from pixelai.perception import perceive
    from tests.toy_models import SmoothModel

    model = SmoothModel(image_shape=(12, 16), seed=3).float().eval()
    truth = np.array([[0.1, -0.05], [0.05, 0.1], [-0.1, 0.0]])
    with torch.no_grad():
        images = model(torch.tensor(truth, dtype=torch.float32)).numpy()
    images = images + 0.05 * np.sin(np.arange(12 * 16).reshape(12, 16)).astype(np.float32)  # a misfit the blur
    mu0 = truth + 0.15  # weighs otherwise, so the two stages' fixed points differ
    params = benchmark_params("shaded", "perception", 2)
    res = run_perception(model, images, mu0, truth, params, 200, method="newton", coarse_blur=2.0)
    x, m0 = torch.tensor(images), torch.tensor(mu0, dtype=torch.float32)
    coarse = perceive(model, x, m0, params, 200, history=True, early_exit=True, method="newton", error_blur=2.0)
    fine = perceive(model, x, coarse.mu, params, 200, history=True, early_exit=True, method="newton")
    assert np.allclose(res["mu"], fine.mu.double().numpy())
    assert np.array_equal(res["steps"], (coarse.steps_run + fine.steps_run).numpy())
    s = int(coarse.steps_run[0])
    for t, mu in ((s - 1, coarse.mu_history[s - 1, 0]), (s, fine.mu_history[0, 0])):  # the joined path
        assert res["joint_error"][t, 0] == pytest.approx(np.degrees(np.linalg.norm(mu.double().numpy() - truth[0])),
                                                          rel=1e-5)
    assert np.abs(coarse.mu - fine.mu).max() > 1e-4  # the fine stage moved


def test_runs_recorded_before_the_start_rule_resume_with_it_off(tmp_path):
    from pixelai.benchmark.run import _check_config

    cfg = BenchmarkConfig(trials=TrialConfig(min_start_coverage=0.0))
    old = cfg.to_json()
    del old["trials"]["min_start_coverage"]
    (tmp_path / "config.json").write_text(json.dumps({"config": old}))
    _check_config(tmp_path, cfg)
    (tmp_path / "config.json").write_text(json.dumps({"config": old}))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig())  # the default draws those trials again


def test_a_resumed_run_keeps_where_it_began_and_records_each_resume(tmp_path, monkeypatch):
    from pixelai.benchmark import run as run_module

    cfg = BenchmarkConfig()
    monkeypatch.setattr(run_module, "git_commit", lambda: "a" * 40)
    run_module._record_provenance(tmp_path, cfg, 2, computes=True)
    began = json.loads((tmp_path / "config.json").read_text())
    monkeypatch.setattr(run_module, "git_commit", lambda: "b" * 40)
    run_module._record_provenance(tmp_path, cfg, 1, computes=True)
    run_module._record_provenance(tmp_path, cfg, 1, computes=True)  # resumed twice at the same commit: listed once
    prov = json.loads((tmp_path / "config.json").read_text())
    assert prov["commit"] == "a" * 40 and prov["resumed_commits"] == ["b" * 40]
    assert prov["workers"] == began["workers"] == 2 and prov["torch_threads"] == began["torch_threads"]
    assert [r["commit"] for r in prov["resumes"]] == ["b" * 40] * 2 and prov["resumes"][0]["workers"] == 1
    monkeypatch.setattr(run_module, "git_commit", lambda: "c" * 40)
    run_module._record_provenance(tmp_path, cfg, 1, computes=False)  # only the report written again
    assert json.loads((tmp_path / "config.json").read_text()) == prov
    monkeypatch.setattr(run_module, "git_commit", lambda: "a" * 40)
    run_module._record_provenance(tmp_path, cfg, 1, computes=True)
    assert json.loads((tmp_path / "config.json").read_text())["resumed_commits"] == ["b" * 40]


def test_a_run_made_with_uncommitted_code_says_so(tmp_path, monkeypatch):
    from pixelai.benchmark import run as run_module
    from pixelai.benchmark.report import markdown

    monkeypatch.setattr(run_module, "git_commit", lambda: "d" * 40)
    monkeypatch.setattr(run_module, "uncommitted_changes", lambda: True)
    run_module._record_provenance(tmp_path, BenchmarkConfig(), 1, computes=True)
    prov = json.loads((tmp_path / "config.json").read_text())
    assert prov["uncommitted_changes"] is True
    assert "commit `dddddddddddd` with uncommitted changes," in markdown({"provenance": prov, "results": {}})
    monkeypatch.setattr(run_module, "uncommitted_changes", lambda: False)
    run_module._record_provenance(tmp_path, BenchmarkConfig(), 1, computes=True)
    prov = json.loads((tmp_path / "config.json").read_text())
    assert prov["uncommitted_changes"] is True and prov["resumes"][0]["uncommitted_changes"] is False
    # a run recorded before the flag: unknown where it began; a resume with uncommitted code shows in the header
    old = {k: v for k, v in prov.items() if k not in ("uncommitted_changes", "resumes")}
    (tmp_path / "config.json").write_text(json.dumps(old))
    monkeypatch.setattr(run_module, "uncommitted_changes", lambda: True)
    run_module._record_provenance(tmp_path, BenchmarkConfig(), 1, computes=True)
    prov = json.loads((tmp_path / "config.json").read_text())
    assert prov["uncommitted_changes"] is None and prov["resumes"][0]["uncommitted_changes"] is True
    assert "commit `dddddddddddd`, resumed with uncommitted changes," in markdown({"provenance": prov, "results": {}})


def test_a_refused_resume_names_the_settings_that_differ(tmp_path):
    from pixelai.benchmark.run import _check_config, _record_provenance

    _record_provenance(tmp_path, BenchmarkConfig(), 1, computes=True)
    with pytest.raises(ValueError, match=r"same configuration to resume; got chunk: 100 there, 50 now\. Use"):
        _check_config(tmp_path, BenchmarkConfig(chunk=50))


def test_per_level_counts_that_agree_at_the_levels_run_are_one_int(tmp_path):
    from pixelai.benchmark.run import _check_config, _record_provenance

    assert BenchmarkConfig(perception_starts=(1, 1, 1)).perception_starts == 1
    assert BenchmarkConfig(levels=(3,), perception_starts=(1, 1, 4)).perception_starts == 4
    assert BenchmarkConfig(levels=(1, 2), action_goal_inference=(1, 1, 4)).action_goal_inference == 1
    assert BenchmarkConfig(levels=(2, 3), perception_starts=(1, 1, 4)).perception_starts == (1, 1, 4)
    _record_provenance(tmp_path, BenchmarkConfig(levels=(3,), perception_starts=4), 1, computes=True)
    _check_config(tmp_path, BenchmarkConfig(levels=(3,), perception_starts=(1, 1, 4)))
    recorded = json.loads((tmp_path / "config.json").read_text())  # a tuple recorded before: still resumes
    recorded["config"]["perception_starts"] = [2, 3, 4]
    (tmp_path / "config.json").write_text(json.dumps(recorded))
    _check_config(tmp_path, BenchmarkConfig(levels=(3,), perception_starts=4))
    with pytest.raises(ValueError, match=r"Expected a level in \(1, 2, 3\); got 4"):
        BenchmarkConfig(perception_starts=(1, 1, 4)).starts_for(4)


def test_a_goal_tolerance_of_zero_is_refused():
    with pytest.raises(ValueError, match="Expected action_goal_tol > 0"):
        BenchmarkConfig(action_goal_inference=1, action_goal_tol=0.0)


def test_runs_recorded_before_a_setting_existed_resume(tmp_path):
    from pixelai.benchmark.run import _check_config

    off = dict(action_trust_window=0, action_limit_tol=0, efference_copy=False, action_reperceive=0)
    cfg = BenchmarkConfig(**off, noise_streams="chunk", perception_blur=0)  # what runs before had
    old = cfg.to_json()
    for key in ("action_ridge", "action_trust_window", "action_blur", "action_blur_when_still", "action_blur_above",
                "action_limit_tol", "efference_copy", "action_reperceive", "noise_streams", "action_patience",
                "action_stall_window", "action_stall_tol", "perception_blur", "perception_coarse_blur",
                "perception_robust_scale", "perception_starts", "perception_candidates", "perception_start_separation",
                "action_goal_inference", "action_goal_tol"):
        del old[key]
    (tmp_path / "config.json").write_text(json.dumps({"config": old}))
    _check_config(tmp_path, cfg)  # the run had the settings' original values
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(action_ridge=0.01))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(action_trust_window=10))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(**{**off, "action_blur": 2.0}, noise_streams="chunk", perception_blur=0))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(**{**off, "action_limit_tol": 0.002}, noise_streams="chunk",
                                                perception_blur=0))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(**{**off, "efference_copy": True}, noise_streams="chunk",
                                                perception_blur=0))
    with pytest.raises(ValueError, match="same configuration"):
        _check_config(tmp_path, BenchmarkConfig(**{**off, "action_reperceive": 20}, noise_streams="chunk",
                                                perception_blur=0))
    with pytest.raises(ValueError, match="same configuration"):  # they drew one noise stream per chunk
        _check_config(tmp_path, BenchmarkConfig(**off, noise_streams="trial", perception_blur=0))
    with pytest.raises(ValueError, match="same configuration"):  # their perception had no blur
        _check_config(tmp_path, BenchmarkConfig(**off, noise_streams="chunk"))
    with pytest.raises(ValueError, match="same configuration"):  # they perceived from the test pose alone
        _check_config(tmp_path, BenchmarkConfig(**off, noise_streams="chunk", perception_blur=0, perception_starts=4))
    with pytest.raises(ValueError, match="same configuration"):  # they stopped by the still rule alone
        _check_config(tmp_path, BenchmarkConfig(**off, noise_streams="chunk", perception_blur=0, action_stall_window=100))


def test_chunks_recorded_before_a_curve_existed_still_merge(tmp_path):
    from pixelai.benchmark.run import load_results

    (tmp_path / "chunks").mkdir()
    old = {"q": np.zeros((2, 4)), "joint_error": np.ones((5, 2), np.float32), "seconds": np.float64(1.0)}
    np.savez(tmp_path / "chunks" / "m_action_L1_000.npz", **old)
    np.savez(tmp_path / "chunks" / "m_action_L1_001.npz", **old, action_ridge=np.zeros((5, 3), np.float32))
    merged = load_results(tmp_path, "m", "action", 1)
    assert merged["joint_error"].shape == (5, 4) and merged["q"].shape == (4, 4) and "action_ridge" not in merged
    for chunk in ("000", "001"):  # the per-step series concatenate along their trial axis
        np.savez(tmp_path / "chunks" / f"n_action_L1_{chunk}.npz", q=np.zeros((2, 4)),
                 goal_error=np.ones((5, 2), np.float32), q_history=np.zeros((5, 2, 4), np.float32))
    merged = load_results(tmp_path, "n", "action", 1)
    assert merged["goal_error"].shape == (5, 4) and merged["q_history"].shape == (5, 4, 4)


def test_a_trials_action_does_not_depend_on_its_chunk(trial_set):
    """With one noise stream per trial, a trial run alone follows the same path as in a chunk."""
    from pixelai import load_forward_model
    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_action
    from renderers.nao_world import NaoWorld

    model = load_forward_model("decoder").eval()
    target, starts = trial_set.trials(2)
    rows = np.arange(3)
    params = benchmark_params("decoder", "action", 2, "newton")
    kw = dict(method="newton", action_error="goal", action_trust_window=10)
    with NaoWorld(noise_std=0.007) as world:
        def run(sel):
            return run_action(model, world, trial_set.core_images[target[sel]], trial_set.cores[target[sel]],
                              starts[sel], params, 40, noise_seed=[100 + int(r) for r in sel], **kw)

        together, alone = run(rows), run(rows[1:2])
        with pytest.raises(ValueError, match="3 noise seeds"):
            run_action(model, world, trial_set.core_images[target[rows]], trial_set.cores[target[rows]],
                       starts[rows], params, 5, noise_seed=[1, 2], **kw)
    # the same frames' noise; float32 arithmetic on a batch of 3 or 1 differs in the last bits (1e-8
    # rad at step 6), which the closed loop grows to about 5e-5 rad (0.003 deg) by step 40
    np.testing.assert_allclose(alone["q_history"][:, 0], together["q_history"][:, 1], atol=2e-4)
    np.testing.assert_allclose(alone["goal_error"][:, 0], together["goal_error"][:, 1], rtol=1e-3)
    assert together["q_history"].shape == (40, 3, 4) and np.all(np.isfinite(together["goal_error"]))


def test_a_stop_rule_replayed_on_a_recording_stops_where_a_run_with_it_does(trial_set):
    """experiments/action_stop_rules.py's premise: with a noise stream per trial, replaying a rule on a
    recording made without it gives the steps (and q) of a run made with it."""
    from pixelai import load_forward_model
    from pixelai.benchmark.params import benchmark_params
    from pixelai.benchmark.runner import run_action
    from pixelai.benchmark.stopping import replay_stops
    from renderers.nao_world import NaoWorld

    model = load_forward_model("decoder").eval()
    target, starts = trial_set.trials(1)
    sel = np.arange(4)
    params = benchmark_params("decoder", "action", 1, "newton")
    with NaoWorld(noise_std=0.007) as world:
        def run(**rule):
            return run_action(model, world, trial_set.core_images[target[sel]], trial_set.cores[target[sel]],
                              starts[sel], params, 150, noise_seed=[7 + int(r) for r in sel], method="newton",
                              action_error="goal", action_trust_window=10, min_steps=20, **rule)

        recorded, ruled = run(patience=30), run(patience=10, stall_window=15)
    replayed = replay_stops(recorded["q_history"], starts[sel], recorded["goal_error"], recorded["steps"],
                            patience=10, stall_window=15, min_steps=20)
    np.testing.assert_array_equal(replayed, ruled["steps"])
    assert np.any(ruled["steps"] < recorded["steps"])
    last = recorded["q_history"][replayed - 1, np.arange(len(sel))]
    np.testing.assert_allclose(last, ruled["q"], atol=1e-4)


def test_model_options_from_the_command_line():
    import argparse

    from pixelai.benchmark.cli import add_arguments, config_from_args

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    cfg = config_from_args(ap.parse_args(["--model-option", "decoder:path=runs/mine/best.pt"]))
    assert cfg.options_for("decoder") == {"path": "runs/mine/best.pt"} and cfg.options_for("silhouette") == {}
    with pytest.raises(SystemExit, match="MODEL:KEY=VALUE"):
        config_from_args(ap.parse_args(["--model-option", "decoder-path"]))
    cfg = config_from_args(ap.parse_args(["--action-patience", "10", "--action-stall-window", "200",
                                          "--action-stall-tol", "0.05", "--noise-streams", "chunk",
                                          "--perception-blur", "1.5"]))
    assert (cfg.action_patience, cfg.action_stall_window, cfg.action_stall_tol, cfg.noise_streams,
            cfg.perception_blur) == (10, 200, 0.05, "chunk", (("decoder", 1.5), ("silhouette", 1.5)))
    cfg = config_from_args(ap.parse_args(["--perception-blur", "silhouette=1", "decoder=0"]))
    assert cfg.perception_blur == (("silhouette", 1.0),)
    assert config_from_args(ap.parse_args([])).perception_blur == (("decoder", 2.0),)
    assert config_from_args(ap.parse_args([])).efference_copy is True
    assert config_from_args(ap.parse_args([])).trials.min_start_coverage == 0.025
    assert config_from_args(ap.parse_args(["--min-start-coverage", "0"])).trials.min_start_coverage == 0.0
    assert config_from_args(ap.parse_args(["--efference-copy", "off"])).efference_copy is False
    assert config_from_args(ap.parse_args(["--method", "gradient"])).efference_copy is False
    assert config_from_args(ap.parse_args(["--action-reperceive", "15"])).action_reperceive == 15
    assert config_from_args(ap.parse_args([])).action_reperceive == 20
    assert config_from_args(ap.parse_args(["--action-error", "prediction"])).action_reperceive == 0
    for bad in (["2", "decoder=1"], ["decoder=x"], ["two"]):
        with pytest.raises(SystemExit, match="PIXELS"):
            config_from_args(ap.parse_args(["--perception-blur", *bad]))



def test_a_model_that_does_not_load_stops_the_run_before_any_work(tmp_path):
    from pixelai.benchmark import run_benchmark

    bad = [BenchmarkConfig(models=("decoder",), model_options=(("decoder", "widht", "2"),)),
           BenchmarkConfig(models=("decoder",), model_options=(("decoder", "path", str(tmp_path / "none.pt")),)),
           BenchmarkConfig(models=("decoder",), device="gpu")]
    for cfg, match in zip(bad, ["among .*got \\['widht'\\]", "none.pt", "device 'gpu'"]):
        with pytest.raises(ValueError, match=f"Expected model 'decoder' to load .*{match}"):
            run_benchmark(tmp_path / "out", cfg, show_progress=False)
        assert not (tmp_path / "out").exists()  # no trial set built, no config written


def test_trial_seed_and_noise_are_validated():
    for bad in (dict(seed=-3), dict(seed=1.5), dict(noise_std=-0.5), dict(noise_std=7.0), dict(noise_std=float("nan"))):
        with pytest.raises(ValueError, match="Expected (seed an int >= 0|noise_std in \\[0, 1\\))"):
            TrialConfig(**bad)


def test_starts_per_level_reach_their_levels_only(tmp_path):
    from pixelai.benchmark import run_benchmark

    cfg = BenchmarkConfig(models=("decoder",), tasks=("perception",), levels=(1, 2),
                          trials=TrialConfig(n_cores=2, tests_per_core=1, seed=0), perception_steps=30,
                          perception_starts=(1, 3, 1), perception_candidates=50)
    summary = run_benchmark(tmp_path, cfg, show_progress=False)["results"]["decoder"]["perception"]
    assert "multi_start" not in summary["1"]
    assert summary["2"]["multi_start"]["starts"] == 3
    assert "decoder, level 2: multi-start perception, 3 starts" in (tmp_path / "summary.md").read_text()

# -- a reduced benchmark: resumable results and the regression thresholds -----------------------
REDUCED = dict(n_cores=3, tests_per_core=2, seed=0)


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    from pixelai.benchmark import run_benchmark

    out = tmp_path_factory.mktemp("bench")
    cfg = BenchmarkConfig(models=("decoder", "silhouette"), levels=(1, 2), trials=TrialConfig(**REDUCED),
                          perception_steps=60, action_steps=400, chunk=3)
    return out, cfg, run_benchmark(out, cfg, show_progress=False)


def test_results_directory_is_complete(reduced_run):
    out, cfg, summary = reduced_run
    for name in ("config.json", "trials.npz", "trials.csv", "summary.json", "summary.md",
                 "plots/perception_curves.png", "plots/action_curves.png", "plots/perception_examples.png"):
        assert (out / name).is_file(), name
    rows = (out / "trials.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 * 2 * 6  # models x tasks x levels x trials
    table = list(csv.DictReader(rows))
    for name in cfg.models:
        for level in cfg.levels:  # the CSV's success column is the summary's success
            flags = [int(r["success"]) for r in table if (r["model"], r["task"], r["level"]) == (name, "action", str(level))]
            assert np.mean(flags) == summary["results"][name]["action"][str(level)]["success_rate"]
    prov = json.loads((out / "config.json").read_text())
    assert prov["seed"] == 0 and "commit" in prov and "machine" in prov
    text = (out / "summary.md").read_text()
    assert "paper (Gazebo)" in text
    assert "**A reduced run** (3 cores (full: 50), 2 tests per core (full: 10), at most 60 perception steps " \
           "(full: 5000), at most 400 action steps (full: 1500))" in text
    assert not list(out.rglob("*.tmp*"))


def test_the_full_benchmark_is_not_called_reduced():
    from pixelai.benchmark.report import _reduced

    full = json.loads(json.dumps(BenchmarkConfig().to_json()))
    assert _reduced(full) == ""
    full["action_steps"] = 1499
    assert _reduced(full) == "at most 1499 action steps (full: 1500)"


def test_interrupted_run_resumes_to_the_same_result(reduced_run):
    from pixelai.benchmark import run_benchmark

    out, cfg, summary = reduced_run
    chunk = out / "chunks" / "decoder_perception_L2_001.npz"
    action = out / "chunks" / "silhouette_action_L1_000.npz"  # its world noise is the chunk's own
    before, before_q = np.load(chunk)["mu"], np.load(action)["q"]
    chunk.unlink()
    action.unlink()
    again = run_benchmark(out, cfg, show_progress=False)
    assert np.array_equal(np.load(chunk)["mu"], before)
    assert np.array_equal(np.load(action)["q"], before_q)

    def metrics(s):
        return {(m, t, lvl): {k: v for k, v in r.items() if k != "seconds"}
                for m, tasks in s["results"].items() for t, levels in tasks.items() for lvl, r in levels.items()}

    assert metrics(again) == metrics(summary)
    with pytest.raises(ValueError, match="same configuration"):
        run_benchmark(out, BenchmarkConfig(models=("decoder",), trials=TrialConfig(**REDUCED)), show_progress=False)


def test_workers_give_the_same_chunks(reduced_run, tmp_path):
    from pixelai.benchmark import run_benchmark

    out, cfg, _ = reduced_run
    sub = BenchmarkConfig(**{**cfg.__dict__, "models": ("decoder",), "levels": (1,)})
    run_benchmark(tmp_path, sub, show_progress=False, workers=2)
    assert json.loads((tmp_path / "config.json").read_text())["workers"] == 2
    for path in sorted((tmp_path / "chunks").glob("*.npz")):
        mine, theirs = np.load(path), np.load(out / "chunks" / path.name)
        for key in ("mu", "steps", "visual_error") + (("q",) if "action" in path.name else ()):
            assert np.array_equal(mine[key], theirs[key]), (path.name, key)
    assert len(list((tmp_path / "chunks").glob("*.npz"))) == 4  # 2 tasks x 2 chunks of level 1
    with pytest.raises(ValueError, match="workers"):
        run_benchmark(tmp_path, sub, show_progress=False, workers=0)


def test_action_on_cores_repeats_the_benchmarks_trials(reduced_run, monkeypatch):
    """experiments/action_on_cores.py with the run's settings gives the run's own results for a core's
    tests (each trial has its own noise stream); a changed setting is recorded and bad input is refused."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from action_on_cores import parse_settings, run_cores

    from pixelai.benchmark.run import load_results
    from pixelai.benchmark.trials import TrialSet

    out, cfg, _ = reduced_run
    trials = TrialSet.load(out / "trials.npz")
    report = run_cores(trials, [1], 2, "silhouette", {}, {"action_steps": cfg.action_steps})
    run = load_results(out, "silhouette", "action", 2)
    rows = np.flatnonzero(run["target"] == 1)
    expected = np.degrees(np.abs(run["q"][rows] - run["truth"][rows])).max(axis=1)
    np.testing.assert_allclose(report["cores"][1]["max_error_deg"], np.round(expected, 2), atol=0.011)
    assert report["trials"] == 2 and report["settings"]["action_blur"] == cfg.action_blur
    assert parse_settings(["action_blur=0", "action_blur_when_still=5"]) == {"action_blur": 0.0,
                                                                              "action_blur_when_still": 5}
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        parse_settings(["perception_steps=3"])
    with pytest.raises(SystemExit, match="as int"):
        parse_settings(["action_patience=2.5"])
    assert parse_settings(["efference_copy=False"]) == {"efference_copy": False}
    assert parse_settings(["action_reperceive=20"]) == {"action_reperceive": 20}
    with pytest.raises(SystemExit, match="as bool"):
        parse_settings(["efference_copy=0"])
    with pytest.raises(SystemExit, match="cores in 0..2"):
        run_cores(trials, [3], 2, "silhouette", {}, {})


def test_workers_take_the_longest_chunks_first():
    from pixelai.benchmark.run import _longest_first

    jobs = [("m", "perception", 1, 0), ("m", "action", 1, 0), ("m", "action", 3, 0), ("m", "action", 3, 1),
            ("m", "perception", 3, 0), ("m", "action", 2, 0)]
    assert [job[1:] for job in _longest_first(jobs)] == [("action", 3, 0), ("action", 3, 1), ("action", 2, 0),
                                                          ("action", 1, 0), ("perception", 3, 0), ("perception", 1, 0)]


# Measured on this reduced run with the shipped decoder (stage 6, test MSE 0.000712), 2-core CPU,
# one thread, each action trial with its own noise stream and the decoder's perception blur of
# 2 px: decoder perception mean MAE 0.89 / 1.26 deg (L1 / L2; 60 steps are short for level 2
# here, where the full run's level 2 improved on stage 5's), action success 6/6 and 6/6. Stage 5
# gave mean MAE 0.92 / 0.92 deg (0.86 / 0.86 without the blur), action success 6/6 and 6/6 with the default trust window (with one
# noise stream per chunk the same; without the window 6/6 and 5/6; with the paper's action error
# x - g(mu): 6/6 and 2/6; 250 steps are short for level 2); silhouette perception 0.83 / 0.83 deg,
# action success 6/6 and 4/6 (paper's: 6/6 and 2/6). The full run (50 x 10 trials, README,
# results/s11_full and results/s11_perception_blur2) measured mean MAE 1.26 / 1.54 (decoder stage 5;
# stage 6, results/s14_width1_lowcov_full: 1.00 / 1.30) and 0.94 / 1.87 (silhouette), action success
# 89.2 / 85.4 % (decoder stage 5; stage 6: 90.2 / 86.4 %) and 97.8 / 94.6 % (silhouette): the
# thresholds add a margin (one trial for the action) to the reduced run's values.
# With the efference copy (the default since commit d8ef228) the arm reaches its goal later (full
# run, level 2: median 356 steps against 280), so the action runs 400 steps here: success 6/6 at
# both levels for both models (median steps: decoder 164 / 380, silhouette 191 / 353); in 250
# steps the decoder's level 2 had 2/6 (6/6 without the copy), the silhouette's 3/6 (4/6). The full
# runs: 92.8 / 89.4 % (decoder, results/s16_decoder_efference) and 97.8 / 94.4 % (silhouette,
# results/s16_silhouette_efference). With the re-perception when still as well (the default since
# commit 3b6c380) still 6/6 for all four; full runs 93.0 / 90.2 % (results/s17_decoder_reperceive)
# and 97.8 / 94.6 % (results/s17_silhouette_reperceive).
PERCEPTION_MAX_MAE = {("decoder", "1"): 1.1, ("decoder", "2"): 1.45, ("silhouette", "1"): 1.2, ("silhouette", "2"): 1.2}
ACTION_MIN_SUCCESS = {("decoder", "1"): 0.8, ("decoder", "2"): 0.8, ("silhouette", "1"): 0.8, ("silhouette", "2"): 0.8}


@pytest.mark.parametrize("key", sorted(PERCEPTION_MAX_MAE))
def test_regression_perception_mae(reduced_run, key):
    res = reduced_run[2]["results"][key[0]]["perception"][key[1]]
    assert res["failed"] == 0
    assert res["mean_mae_deg"] <= PERCEPTION_MAX_MAE[key], res["mae_deg"]


@pytest.mark.parametrize("key", sorted(ACTION_MIN_SUCCESS))
def test_regression_action_success(reduced_run, key):
    res = reduced_run[2]["results"][key[0]]["action"][key[1]]
    assert res["failed"] == 0
    assert res["success_rate"] >= ACTION_MIN_SUCCESS[key], res["goal_error_deg"]


@pytest.fixture(scope="module")
def reduced_shaded_run(tmp_path_factory):
    from pixelai.benchmark import run_benchmark

    cfg = BenchmarkConfig(models=("shaded",), levels=(1, 2), trials=TrialConfig(**REDUCED),
                          perception_steps=60, action_steps=700, chunk=6)
    return run_benchmark(tmp_path_factory.mktemp("bench_shaded"), cfg, show_progress=False)


# The shaded silhouette on the reduced run's trials (perception coarse to fine by default), one
# thread: perception mean MAE 0.327 / 0.325 deg (levels 1 / 2; the decoder's 0.89 / 1.26 above),
# action success 6/6 and 6/6. Its action reaches the goal later than the decoder's (50 cores x 1
# test, results/s26_action_50x1: median 466 steps at level 2 against the width-2 decoder's 372), so
# it runs 700 steps here: in 400 its level 2 had 3/6. The full perception run
# (results/s26_shaded_perc_full) measured mean MAE 0.261 / 0.418 deg; the action run above 98 % and
# 98 % success. The thresholds add a margin (one trial for the action).
SHADED_MAX_MAE = {"1": 0.45, "2": 0.45}
SHADED_MIN_SUCCESS = {"1": 0.8, "2": 0.8}


@pytest.mark.parametrize("level", sorted(SHADED_MAX_MAE))
def test_regression_shaded_perception_mae(reduced_shaded_run, level):
    res = reduced_shaded_run["results"]["shaded"]["perception"][level]
    assert res["failed"] == 0
    assert res["mean_mae_deg"] <= SHADED_MAX_MAE[level], res["mae_deg"]


@pytest.mark.parametrize("level", sorted(SHADED_MIN_SUCCESS))
def test_regression_shaded_action_success(reduced_shaded_run, level):
    res = reduced_shaded_run["results"]["shaded"]["action"][level]
    assert res["failed"] == 0
    assert res["success_rate"] >= SHADED_MIN_SUCCESS[level], res["goal_error_deg"]


def test_perception_error_breakdown_known_answer(monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from perception_error_breakdown import breakdown

    truth = np.zeros((4, 4))
    # core 0: both tests off by +2 deg on joint 0 (a bias); core 1: -0.5 and +0.5 deg (a spread).
    mu = np.radians([[2, 0, 0, 0], [2, 0, 0, 0], [-0.5, 0, 0, 0], [0.5, 0, 0, 0]])
    out = breakdown(np.array([0, 0, 1, 1]), mu, truth)
    assert out["all_joints_within_1deg"] == 0.5 and out["within_1deg"]["LShoulderPitch"] == 0.5
    assert out["mean_abs_core_bias_deg"]["LShoulderPitch"] == 1.0  # (2 + 0) / 2
    assert out["mean_within_core_std_deg"]["LShoulderPitch"] == 0.25  # (0 + 0.5) / 2
    assert out["mae_deg"]["LShoulderPitch"] == 1.25 and out["cores"] == 2
    assert out["gross_errors"] == {"threshold_deg": 5.0, "trials": 0, "cores": []}
    off = breakdown(np.array([0, 1, 1]), np.radians([[0, 0, 4.9, 0], [0, 0, 0, -5.1], [0, 0, 0, 0]]), truth[:3])
    assert off["gross_errors"] == {"threshold_deg": 5.0, "trials": 1, "cores": [1]}


def test_action_runs_compare_known_answer(monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from action_runs_compare import run_figures

    # (largest joint error deg, success, steps, goal core): a success, a near failure, a far one that ran
    # every step, and another failure at the far one's core
    out = run_figures({0: (0.5, True, 100, 7), 1: (3.0, False, 200, 9), 2: (60.0, False, 1500, 3),
                       3: (4.0, False, 300, 3)}, 45.0, 1500)
    assert out == {"trials": 4, "success_rate": 0.25, "failures": 3, "failures_beyond_45deg": 1,
                   "ran_every_step": 1, "steps": 2100, "failures_per_core": {"3": 2, "9": 1}}
    assert list(out["failures_per_core"]) == ["3", "9"]  # most failures first


def test_action_failure_landscape_known_answer(monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from action_failure_landscape import is_local_minimum, neighbours

    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 0.2])
    got = neighbours(np.array([0.0, 0.15]), 0.1, lower, upper)  # +0.1 on joint 2 leaves its limit
    np.testing.assert_allclose(got, [[0.1, 0.15], [-0.1, 0.15], [0.0, 0.05]])
    bowl = lambda q: float(((q - [0.5, 0.0]) ** 2).sum())  # noqa: E731
    for q, expected in (([0.5, 0.0], True), ([0.3, 0.0], False)):
        q = np.array(q)
        assert is_local_minimum(bowl(q), np.array([bowl(p) for p in neighbours(q, 0.1, lower, upper)])) is expected


def test_action_stop_rules_known_answer(monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from action_stop_rules import rule_figures

    steps = 100
    q = np.zeros((steps, 2, 4), np.float32)
    q[:, 0, 0] = np.radians(np.linspace(10, 0, steps))  # trial 0 reaches its goal only at the end
    q[:, 1, 0] = np.radians(np.r_[np.linspace(10, 1, 50), np.full(50, 1.0)])  # trial 1 there by step 50, then still
    # trial 0's observed error pauses at 0.5 for 40 steps on its way down; trial 1's stays at 0.1 from step 50
    err = np.c_[np.r_[np.linspace(1.0, 0.5, 30), np.full(40, 0.5), np.linspace(0.5, 0.01, 30)],
                np.r_[np.linspace(1.0, 0.1, 50), np.full(50, 0.1)]].astype(np.float32)
    r = {"q_history": q, "start": np.radians([[10.0, 0, 0, 0]] * 2), "goal_error": err,
         "steps": np.array([100, 100]), "truth": np.zeros((2, 4)), "failed": np.zeros(2, bool)}
    ok = np.array([True, True])
    got = rule_figures(r, ok, 0, patience=30, stall_window=0, stall_tol=0.02)
    assert (got["trial_steps"], got["steps_median"], got["lost"]) == (180, 90.0, 0)  # 100, and 50 + 30 still
    got = rule_figures(r, ok, 0, patience=30, stall_window=20, stall_tol=0.02)
    # trial 0 stops in its pause (step 50, 5 deg off: lost), trial 1 20 steps into its plateau (step 70, 1 deg off)
    assert (got["trial_steps"], got["lost"], got["gained"], got["success_rate"]) == (120, 1, 0, 0.5)
    assert got["trial_steps_ratio"] == 0.6


def test_a_worker_stops_when_its_parent_is_killed():
    """The benchmark's workers watch their parent: killed outright, it leaves no worker running on."""
    if not os.path.isdir("/proc/self"):
        pytest.skip("needs /proc to see whether a process lives")
    import signal
    import subprocess
    import sys

    child = ("import sys; from pixelai.benchmark.run import _exit_with_parent; "
             "_exit_with_parent(int(sys.argv[1]), poll=0.05)")
    parent_code = ("import os, subprocess, sys, time; "
                   f"p = subprocess.Popen([sys.executable, '-c', {child!r}, str(os.getpid())]); "
                   "print(p.pid, flush=True); time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    time.sleep(0.5)
    assert _alive(worker), "the worker should run while its parent lives"
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(worker)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_perception_over_seeds_known_answer(monkeypatch, tmp_path):
    """Mean, min, max and the ratio to Table 2 over runs that differ only in their trial seed."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    from perception_over_seeds import main

    from pixelai.benchmark.metrics import PAPER_TABLE2

    def write_run(name, seed, mae, blur=2.0, **action):
        config = {"models": ["decoder"], "tasks": ["perception"], "levels": [1], "perception_blur": blur,
                  "trials": {"n_cores": 50, "seed": seed}, "action_steps": 1500, "efference_copy": True, **action}
        perception = {"1": {"mae_deg": {j: {"mean": m, "std": 0.0} for j, m in zip(JOINT_NAMES, mae)}}}
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(
            {"provenance": {"config": config}, "results": {"decoder": {"perception": perception}}}))
        return str(tmp_path / name)

    a = write_run("a", 0, [1.0, 2.0, 3.0, 4.0])
    b = write_run("b", 1, [3.0, 2.0, 1.0, 0.0])
    report = main(["--results", a, b, "--levels", "1", "--out", str(tmp_path / "seeds.json")])
    level = report["levels"]["1"]
    assert list(level["mean"].values()) == [2.0, 2.0, 2.0, 2.0]
    assert list(level["min"].values()) == [1.0, 2.0, 1.0, 0.0] and list(level["max"].values()) == [3.0, 2.0, 3.0, 4.0]
    assert list(level["mean_over_paper"].values()) == [round(2.0 / m, 3) for m, _ in PAPER_TABLE2[1]]
    assert json.loads((tmp_path / "seeds.json").read_text()) == report
    acting = write_run("d", 3, [2.0] * 4, action_steps=300, efference_copy=False, action_patience=10)
    assert main(["--results", a, acting, "--levels", "1"])["levels"]["1"]["mean"]["LElbowRoll"] == 3.0
    newer = write_run("e", 4, [2.0] * 4, perception_robust_scale=[])  # recorded after the setting existed
    assert main(["--results", a, newer, "--levels", "1"])["levels"]["1"]["mean"]["LElbowRoll"] == 3.0
    robust = write_run("f", 5, [2.0] * 4, perception_robust_scale=[["decoder", 0.3]])
    other = write_run("c", 2, [0.0] * 4, blur=0.0)
    for bad in ([a, other], [a, robust], [a, a], [a, str(tmp_path / "none")], [a, b, "--levels", "2"]):
        with pytest.raises(SystemExit):  # another setting, the same seed twice, no run, no such level
            main(["--results", *bad])
