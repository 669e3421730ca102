"""Experiment configs and suites: every shipped file validates; bad files fail naming the file, key and allowed values."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from sb3_qmix.experiments.build import check_expert_files
from sb3_qmix.experiments.config import (
    DEFAULT_CONFIG,
    ConfigError,
    config_from_dict,
    load_config,
    merge,
)
from sb3_qmix.experiments.suite import load_suite

CONFIGS = Path(__file__).resolve().parent.parent / "examples" / "configs"
SHIPPED = sorted(p.name for p in CONFIGS.glob("*.yaml") if not p.name.endswith("_suite.yaml"))
SUITES = sorted(p.name for p in CONFIGS.glob("*_suite.yaml"))


def write(tmp_path: Path, text: str, name: str = "exp.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------------------------- shipped files


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_validates(name):
    config = load_config(CONFIGS / name)
    assert config.name == name.removesuffix(".yaml")
    real_envs = ("rware:rware-tiny-2ag-v2", "lbforaging:Foraging-8x8-2p-2f-coop-v3")  # real_envs_suite.yaml
    assert config.env in ("simple_spread_v3", *real_envs) and config.total_timesteps >= 10_000
    assert config.eval.freq > 0 and config.checkpoint.freq > 0
    # a config survives its own round trip (what each run folder keeps as config.yaml)
    again = config_from_dict(config.to_dict())
    assert again.to_dict() == config.to_dict()


@pytest.mark.parametrize("name", SUITES)
def test_every_shipped_suite_validates(name):
    suite = load_suite(CONFIGS / name)
    assert suite.seeds == list(range(len(suite.seeds))) and len(suite.seeds) >= 2 and len(suite.experiments) >= 3


def test_learning_rate_mapping_is_a_linear_schedule_and_bad_ones_are_named(tmp_path):
    config = load_config(write(tmp_path, "algorithm: {learning_rate: {start: 3.0e-3, end: 1.0e-4}}"))
    assert config.algorithm["learning_rate"] == {"start": 3e-3, "end": 1e-4, "end_fraction": 1.0}
    schedule = config.qmix_kwargs()["learning_rate"]
    assert (
        schedule(1.0) == pytest.approx(3e-3)
        and schedule(0.5) == pytest.approx(1.55e-3)
        and schedule(0.0) == pytest.approx(1e-4)
    )
    half = load_config(write(tmp_path, "algorithm: {learning_rate: {start: 1.0e-3, end: 0, end_fraction: 0.5}}"))
    assert half.qmix_kwargs()["learning_rate"](0.5) == 0.0  # decayed over the first half, then held
    assert load_config(write(tmp_path, "algorithm: {learning_rate: 5.0e-4}")).qmix_kwargs()["learning_rate"] == 5e-4
    for text, message in [
        ("{stat: 1.0e-3, end: 0}", r"unknown key 'algorithm\.learning_rate\.stat'\. Did you mean 'start'\?"),
        ("{start: 1.0e-3}", r"'algorithm\.learning_rate' is a linear schedule and needs 'end'"),
        ("{start: fast, end: 0}", r"'algorithm\.learning_rate\.start' must be a number >= 0, got 'fast'"),
        ("{start: 1.0e-3, end: 0, end_fraction: 1.5}", r"'algorithm\.learning_rate\.end_fraction' must be in \(0, 1\]"),
    ]:
        with pytest.raises(ConfigError, match=message):
            load_config(write(tmp_path, f"algorithm: {{learning_rate: {text}}}"))


def test_shipped_configs_are_the_papers_experiments():
    gru, lstm = load_config(CONFIGS / "exp1_qmix_gru.yaml"), load_config(CONFIGS / "exp1_qmix_lstm.yaml")
    assert (gru.policy, gru.policy_kwargs["rnn_type"]) == ("RnnPolicy", "gru")
    assert (lstm.policy, lstm.policy_kwargs["rnn_type"]) == ("RnnPolicy", "lstm")
    attn = load_config(CONFIGS / "exp2_qmix_attn.yaml")
    assert attn.policy == "AttnPolicy" and attn.expert is None
    astar = load_config(CONFIGS / "exp3_qmix_astar.yaml")
    assert astar.expert is not None and astar.expert.planner == "astar" and astar.algorithm["ensemble_size"] == 5
    llm = load_config(CONFIGS / "exp4_qmix_llm.yaml")
    assert llm.expert is not None and llm.expert.planner == "llm" and llm.expert.planner_kwargs.get("model") is None
    tuned = load_config(CONFIGS / "exp5_qmix_llm_finetuned.yaml")
    assert tuned.expert is not None and tuned.expert.planner_kwargs["adapter"] == "runs/finetune/gemma-lora"
    sizes = {k: load_config(CONFIGS / f"ablation_ensemble_{k}.yaml").algorithm["ensemble_size"] for k in (3, 5, 10)}
    assert sizes == {3: 3, 5: 5, 10: 10}
    rates = [
        load_config(CONFIGS / f"ablation_query_rate_{r}.yaml").expert.callback_kwargs["target_query_rate"]
        for r in ("005", "010", "020")
    ]
    assert rates == [0.05, 0.1, 0.2]
    agents = [load_config(CONFIGS / f"ablation_agents_n{n}.yaml").env_kwargs["N"] for n in (3, 5, 8)]
    assert agents == [3, 5, 8]
    single = load_config(CONFIGS / "ablation_astar_single.yaml").expert
    multi = load_config(CONFIGS / "ablation_astar_multi.yaml").expert
    assert single.planner_kwargs["coordinated"] is False and multi.planner_kwargs["coordinated"] is True


def test_missing_finetuned_adapter_fails_with_how_to_make_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the adapter path is relative to the working directory
    config = load_config(CONFIGS / "exp5_qmix_llm_finetuned.yaml")
    with pytest.raises(ConfigError, match=r"runs/finetune/gemma-lora.*does not exist.*sb3-qmix finetune"):
        check_expert_files(config)
    (tmp_path / "runs" / "finetune" / "gemma-lora").mkdir(parents=True)
    check_expert_files(config)  # present: no error


def test_default_config_is_the_readme_job():
    config = load_config()
    assert config.source == str(DEFAULT_CONFIG)
    assert (config.policy, config.env, config.env_kwargs, config.total_timesteps) == (
        "AttnPolicy",
        "simple_spread_v3",
        {"N": 3},
        200_000,
    )
    assert config.algorithm == {} and config.expert is None


# ---------------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (
            "algorithm: {learning_rat: 1.0e-3}",
            r"unknown key 'algorithm\.learning_rat'\. Did you mean 'learning_rate'\?.*"
            r"Allowed keys under 'algorithm': .*batch_size",
        ),
        (
            "learning_rate: 1.0e-3",
            r"unknown key 'learning_rate'\. 'learning_rate' is a QMIX argument: put it under 'algorithm:'",
        ),
        ("algorithm: {policy_kwargs: {}}", r"'policy_kwargs' is a top-level key"),
        ("policy: CnnPolicy", r"'policy' must be one of AttnPolicy, MlpPolicy, RnnPolicy, got 'CnnPolicy'"),
        (
            "policy: MlpPolicy\npolicy_kwargs: {embed_dim: 8}",
            r"'embed_dim' is an argument of AttnPolicy, not of MlpPolicy.*hidden_dim",
        ),
        ("policy: RnnPolicy\npolicy_kwargs: {rnn_type: transformer}", r"'policy_kwargs\.rnn_type' must be one of gru, lstm"),
        ("env: simple_sprad_v3", r"'env' must be one of .*simple_spread_v3.*Did you mean 'simple_spread_v3'\?"),
        ("env_kwargs: {local_ration: 0.5}", r"unknown key 'env_kwargs\.local_ration'\. Did you mean 'local_ratio'\?"),
        ("algorithm: {buffer_size: lots}", r"'algorithm\.buffer_size' must be an integer, got 'lots'"),
        ("algorithm: {double_q: 1}", r"'algorithm\.double_q' must be true or false"),
        ("algorithm: {mixer: vdnn}", r"'algorithm\.mixer' must be one of qmix, vdn, got 'vdnn'\. Did you mean 'vdn'\?"),
        ("expert: {planner: astar}", r"needs the model's uncertainty.*ensemble_size is 1.*ensemble_size: 5"),
        (
            "algorithm: {ensemble_size: 3}\nexpert: {planner: astr}",
            r"'expert\.planner' must be one of astar, hungarian, random, llm, openai.*Did you mean 'astar'",
        ),
        (
            "algorithm: {ensemble_size: 3}\nexpert: {target_query_rat: 0.1}",
            r"unknown key 'expert\.target_query_rat'\. Did you mean 'target_query_rate'",
        ),
        ("algorithm: {ensemble_size: 3}\nexpert: {query_schedule: 1}", r"cannot hold a function"),
        (
            "algorithm: {ensemble_size: 3}\nexpert: {planner: llm, planner_kwargs: {adaptor: x}}",
            r"'expert\.planner_kwargs\.adaptor'\. Did you mean 'adapter'\?.*LLMPlanner",
        ),
        ("algorithm: {ensemble_size: 3}\nexpert: {uncertainty_threshold: high}", r"'adaptive' or a number"),
        ("eval: {freqq: 100}", r"unknown key 'eval\.freqq'\. Did you mean 'freq'\?"),
        ("total_timesteps: -5", r"'total_timesteps' must be >= 1"),
        ("algorithm: [1, 2]", r"'algorithm' must be a mapping"),
    ],
)
def test_bad_config_names_file_key_and_allowed_values(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=pattern) as exc:
        load_config(path)
    assert str(path) in str(exc.value)


def test_error_in_a_base_file_names_that_file(tmp_path):
    write(tmp_path, "algorithm: {gama: 0.9}", "base.yaml")
    child = write(tmp_path, "base: base.yaml\npolicy: MlpPolicy")
    with pytest.raises(ConfigError, match=r"base\.yaml: unknown key 'algorithm\.gama'\. Did you mean 'gamma'"):
        load_config(child)
    write(tmp_path, "base: exp.yaml", "base.yaml")
    with pytest.raises(ConfigError, match="loops back"):
        load_config(child)


def test_yaml_numbers_and_base_merging(tmp_path):
    write(tmp_path, "policy: MlpPolicy\ntotal_timesteps: 1e5\nalgorithm: {learning_rate: 1e-3, gamma: 0.9}", "base.yaml")
    child = write(tmp_path, "base: base.yaml\nalgorithm: {learning_rate: 5e-4, train_freq: [2, episode]}")
    config = load_config(child)
    assert config.total_timesteps == 100_000 and isinstance(config.total_timesteps, int)
    assert config.algorithm == {"learning_rate": 5e-4, "gamma": 0.9, "train_freq": [2, "episode"]}  # merged key by key
    assert config.qmix_kwargs()["train_freq"] == (2, "episode")  # SB3 wants a tuple
    assert config.name == "exp"  # the file's own name, not the base's
    assert merge({"expert": {"planner": "astar"}, "a": 1}, {"expert": None}) == {"expert": None, "a": 1}


# ---------------------------------------------------------------------------------------------- suites


def test_suite_overrides_names_and_seed_count(tmp_path):
    write(tmp_path, "policy: MlpPolicy\ntotal_timesteps: 100")
    suite_path = write(
        tmp_path,
        "seeds: [3, 7]\noverrides: {total_timesteps: 200}\nexperiments:\n  - config: exp.yaml\n"
        "  - name: bigger\n    config: exp.yaml\n    overrides: {policy_kwargs: {hidden_dim: 8}}\n",
        "suite.yaml",
    )
    suite = load_suite(suite_path)
    assert suite.seeds == [3, 7] and list(suite.experiments) == ["exp", "bigger"]
    assert suite.experiments["exp"].total_timesteps == 200 and suite.experiments["bigger"].policy_kwargs == {"hidden_dim": 8}
    assert load_suite(suite_path, seeds=2).seeds == [0, 1]


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("experiment: [exp.yaml]", r"unknown key 'experiment'\. Did you mean 'experiments'\?"),
        ("experiments: [{config: missing.yaml}]", r"missing\.yaml does not exist"),
        (
            "experiments: [{config: exp.yaml, overides: {}}]",
            r"unknown key 'experiments\[0\]\.overides'\. Did you mean 'overrides'",
        ),
        ("experiments: [exp.yaml, exp.yaml]", r"two experiments are named 'exp'"),
        ("seeds: 0\nexperiments: [exp.yaml]", r"'seeds' must be >= 1"),
        (
            "experiments: [{config: exp.yaml, overrides: {algorithm: {tua: 1.0}}}]",
            r"suite\.yaml \(experiments\[0\]\.overrides\): unknown key 'algorithm\.tua'\. Did you mean 'tau'",
        ),
    ],
)
def test_bad_suite_fails_naming_the_key(tmp_path, text, pattern):
    write(tmp_path, "policy: MlpPolicy")
    with pytest.raises(ConfigError, match=pattern):
        load_suite(write(tmp_path, text, "suite.yaml"))


def test_the_papers_expert_configs_pin_the_papers_mechanism_not_the_recipe():
    # exp3-5 and their controls were measured with the gate alone; the callback's defaults (the
    # recipe) would add an expert warm-up, a margin loss and a demonstration share.
    for name in ("exp3_qmix_astar", "exp4_qmix_llm", "exp5_qmix_llm_finetuned", "control_random_expert", "ablation_base"):
        kwargs = load_config(CONFIGS / f"{name}.yaml").expert.callback_kwargs
        assert kwargs["warmup_expert_fraction"] == 0.0 and kwargs["margin_loss_weight"] is None, name
        assert kwargs["expert_batch_share"] is None and kwargs["protected_fraction"] == 0.0, name
    recipe = load_suite(CONFIGS / "expert_suite.yaml").experiments["astar"].expert.callback_kwargs
    assert recipe == {}, "the expert suite measures the callback's defaults"


# ---------------------------------------------------------------------------------------------- hints that point the right way


def test_hints_point_at_what_was_meant(tmp_path):
    pytest.importorskip("lbforaging")
    cases = [
        # a typo in a gym id: the nearest registered id, not "give 'package.module:function'"
        ("env: lbforaging:Foraging-8x8-2p-2f-coop-v9", r"Did you mean 'lbforaging:Foraging-8x8-2p-2f-coop-v3'\?"),
        ("env: simple_sprad_v3", r"Did you mean 'simple_spread_v3'\?"),
        # a key that differs only in case
        ("env_kwargs: {n: 4}", r"unknown key 'env_kwargs\.n'\. Did you mean 'N'\?"),
        ("env_kwargs: {n: 4}\nvectorized: false", r"unknown key 'env_kwargs\.n'\. Did you mean 'N'\?"),
        # a learning rate that is neither a number nor a schedule: both forms named
        ("algorithm: {learning_rate: fast}", r"must be a number \(e\.g\. 5\.0e-4\) or a linear schedule \{start: "),
    ]
    for text, message in cases:
        with pytest.raises(ConfigError, match=message):
            load_config(write(tmp_path, text))
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, "env: lbforaging:Foraging-8x8-2p-2f-coop-v9"))
    assert "package.module:function" not in str(exc.value)


def test_an_old_mpe2_name_is_one_behaviour_in_configs_and_python():
    from sb3_qmix.envs.make import env_factory
    from sb3_qmix.envs.mpe2_versions import mpe2_names, resolve_mpe2_name

    other = next((n for n in ("simple_tag_v3", "simple_tag_v4") if n not in mpe2_names()), None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if other is None or resolve_mpe2_name(other) is None:
            pytest.skip("the installed mpe2 has both simple_tag versions")
    with pytest.warns(UserWarning, match="using 'simple_tag_v"):
        env_factory(other)  # Python builds the installed version, with a warning ...
    config = config_from_dict({"env": other, "policy": "MlpPolicy"})  # ... and so does a config (the CLI's path)
    assert config.env == other


def test_an_action_gap_gate_needs_no_ensemble(tmp_path):
    config = load_config(write(tmp_path, "expert: {planner: astar, gate_signal: action_gap}"))
    assert config.expert.callback_kwargs["gate_signal"] == "action_gap"
