"""Experiments described by files: the frozen protocol against the evaluation runs' records, the
sections' validation, ``--set``, the resolved file a run stores and ``--rerun``, the subcommands' help."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from copilot.cli import build_parser, main
from copilot.configfile import apply_sets, parse_set, to_toml
from copilot.errors import ConfigError
from sim.experiment.files import file_from_results, from_doc, load_experiment_file, resolved_text

REPO = Path(__file__).resolve().parents[1]
PROTOCOL = REPO / "experiments" / "protocol.toml"
TINY = REPO / "tests" / "tiny_experiment.toml"
EVALUATION_RUNS = sorted(REPO.glob("results/*/seed[0-9]/results.json"))


def _call(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as stop:
        return int(stop.code or 0)


# ------------------------------------------------------------------------- the protocol
def test_the_protocol_file_is_what_every_committed_evaluation_run_ran() -> None:
    """Each of the twelve results.json's recorded config, rebuilt, equals the protocol file's for
    its task and seed (the output folder aside: it is the command line's)."""
    protocol = load_experiment_file(PROTOCOL)
    assert len(EVALUATION_RUNS) == 12
    for path in EVALUATION_RUNS:
        recorded = json.loads(path.read_text())
        rebuilt = file_from_results(path)[0].config(out="x")
        assert rebuilt == protocol.config(task=recorded["task"], seed=recorded["seed"], out="x"), path
    assert set(protocol.tasks) == {"can", "square", "cubes", "hanoi"} and protocol.seeds == (0, 1, 2)


def test_the_protocol_fine_tunes_with_the_frozen_recipe() -> None:
    from sim.experiment import FROZEN_RECIPE, RECIPES

    train = load_experiment_file(PROTOCOL).config(task="can", seed=0).train
    assert train.recipe == FROZEN_RECIPE
    assert {k: getattr(train, k) for k in RECIPES[FROZEN_RECIPE]} == RECIPES[FROZEN_RECIPE]


def test_the_development_studies_files_load_and_name_development_seeds_only() -> None:
    files = sorted((REPO / "experiments" / "dev").glob("*.toml"))
    assert len(files) >= 3
    for path in files:
        f = load_experiment_file(path)
        assert all(100 <= s <= 199 for s in f.seeds), path
    # The image profile's file is what its run recorded.
    recorded = REPO / "results" / "dev" / "image-profile" / "can-seed100-tiny.json"
    image = load_experiment_file(REPO / "experiments" / "dev" / "image-profile.toml").config(out="x")
    assert file_from_results(recorded)[0].config(out="x") == image
    # A recipe study's file names the recipes it compared, as its recipes.json has them.
    human = load_experiment_file(REPO / "experiments" / "dev" / "recipes-can-human.toml")
    for seed in human.seeds:
        study = json.loads((REPO / "results" / "dev" / "can-human" / f"seed{seed}" / "recipes.json").read_text())
        cfg = human.config(seed=seed)
        assert set(study["recipes"]) == set(human.recipes() or ())
        assert (study["operator"], study["warmup"], study["added"], study["rollouts"]) == (
            cfg.rig.operator,
            cfg.warmup,
            cfg.added,
            cfg.rollouts,
        )


def test_a_seed_or_task_the_file_is_not_for_is_refused_naming_its_list() -> None:
    f = load_experiment_file(PROTOCOL)
    with pytest.raises(ConfigError, match=r"--seed 100: not one of .*protocol.toml's \[protocol\] seeds \(0, 1, 2\)"):
        f.config(task="can", seed=100)
    with pytest.raises(ConfigError, match="--task: .* is for tasks can, square, cubes, hanoi"):
        f.config(seed=0)
    assert load_experiment_file(PROTOCOL, ["protocol.seeds=[100]"]).config(task="can").seed == 100


def test_a_file_that_names_no_seeds_takes_any_but_needs_one(tmp_path: Path) -> None:
    """No default seed: a file without [protocol] seeds never runs an evaluation seed unasked."""
    (tmp_path / "e.toml").write_text('[protocol]\ntasks = ["can"]\nwarmup = 3\n')
    f = load_experiment_file(tmp_path / "e.toml")
    with pytest.raises(ConfigError, match="--seed: .*e.toml lists no \\[protocol\\] seeds: name one with --seed"):
        f.config()
    cfg = f.config(seed=150)
    assert (cfg.task, cfg.seed, cfg.warmup, cfg.out) == ("can", 150, 3, "runs/experiment-can-150")


# ----------------------------------------------------------------------- the resolved file
@pytest.mark.parametrize(
    "sets",
    [
        [],
        ["protocol.obs=image", "rig.image_size=[48, 32]", "model.action_frame=relative", "operator.hand.gain=1.2"],
        ["rig.stage_limits_s=[2, 2]", "rig.layout_seed=101", "finetune.holdout_rule=each", "operator.time_scale=2"],
    ],
)
def test_the_resolved_file_names_every_setting_and_gives_the_same_config_back(sets: list[str]) -> None:
    cfg = load_experiment_file(PROTOCOL, sets).config(task="cubes", seed=2, out="runs/x")
    text = resolved_text(cfg, source=str(PROTOCOL))
    back = from_doc(tomllib.loads(text), "resolved").config(out="runs/x")
    assert back == cfg
    doc = tomllib.loads(text)
    assert doc["protocol"]["tasks"] == ["cubes"] and doc["protocol"]["seeds"] == [2]
    assert set(doc["model"]) >= {"chunk", "d_model", "heads", "dropout", "action_frame"}  # every size, defaults too
    assert set(doc["operator"]["hand"]) == {f.name for f in dataclasses.fields(cfg.rig.hand)}


def test_set_reads_toml_values_and_bare_strings() -> None:
    assert parse_set("protocol.rollouts=10") == (("protocol", "rollouts"), 10)
    assert parse_set("rig.stage_limits_s=[2, 2.5]") == (("rig", "stage_limits_s"), [2, 2.5])
    assert parse_set("operator.profile=fast") == (("operator", "profile"), "fast")
    assert parse_set('operator.profile="fast"') == (("operator", "profile"), "fast")
    assert parse_set("operator.hand.gain = 1.5") == (("operator", "hand", "gain"), 1.5)
    assert parse_set("finetune.holdout_check=false") == (("finetune", "holdout_check"), False)
    doc = apply_sets({"protocol": {"warmup": 20}}, ["protocol.warmup=3", "rig.control_hz=125"])
    assert doc == {"protocol": {"warmup": 3}, "rig": {"control_hz": 125}}
    for bad in ("protocol", "rollouts=3", "=3", "protocol..x=1"):
        with pytest.raises(ConfigError, match="must be section.key=value"):
            parse_set(bad)
    assert tomllib.loads(to_toml({"a": {"x": 1e-5, "y": 2.0, "z": 'q"', "n": None, "s": {"k": [1, 2]}}})) == {
        "a": {"x": 1e-5, "y": 2.0, "z": 'q"', "s": {"k": [1, 2]}}
    }


def test_a_file_that_is_not_toml_or_not_there_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("[protocol\nwarmup = ")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_experiment_file(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="none.toml: no such file"):
        load_experiment_file(tmp_path / "none.toml")
    (tmp_path / "list.toml").write_text('protocol = "can"\n')
    with pytest.raises(ConfigError, match=r"list.toml: protocol: must be a table \[protocol\]"):
        load_experiment_file(tmp_path / "list.toml")


# ------------------------------------------------------------------------- the commands
def test_show_prints_the_resolved_file_and_rerun_of_an_evaluation_run_resolves_to_the_protocol(capsys) -> None:
    assert main(["experiment", "run", str(PROTOCOL), "--task", "can", "--seed", "0", "--out", "o", "--show"]) == 0
    from_protocol = capsys.readouterr().out
    results = REPO / "results" / "can" / "seed0" / "results.json"
    assert main(["experiment", "run", str(results), "--rerun", "--out", "o", "--show"]) == 0
    from_results = capsys.readouterr().out
    body = lambda text: text.split("\n", 1)[1]  # noqa: E731 - the header names the source
    assert body(from_protocol) == body(from_results) and "[finetune]" in from_results


def test_rerun_refuses_what_would_change_the_run_and_a_results_file_needs_rerun(capsys) -> None:
    results = str(REPO / "results" / "can" / "seed0" / "results.json")
    assert _call(["experiment", "run", results, "--rerun", "--task", "square", "--show"]) == 2
    assert "--rerun runs what" in capsys.readouterr().err
    assert _call(["experiment", "run", results, "--rerun", "--seed", "0", "--show"]) == 2  # even the seed it ran
    assert "drop --seed" in capsys.readouterr().err
    assert _call(["experiment", "run", results, "--show"]) == 2
    assert "add --rerun" in capsys.readouterr().err


def test_the_old_spelling_is_refused_with_the_new_one(capsys) -> None:
    assert _call(["experiment", "--task", "can", "--seed", "0"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "copilot experiment run experiments/protocol.toml --task can --seed 0" in err


def _options(parser) -> list[str]:  # type: ignore[no-untyped-def]
    return [a.option_strings[0] for a in parser._actions if a.option_strings and a.option_strings[0] != "-h"]


def _sub(parser, *names: str):  # type: ignore[no-untyped-def]
    import argparse

    for name in names:
        parser = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    return parser


@pytest.mark.parametrize(
    "command",
    [
        ("experiment", "run"),
        ("experiment", "recipes"),
        ("experiment", "alpha"),
        ("experiment", "report"),
        ("train",),
        ("finetune",),
    ],
)
def test_every_subcommands_help_fits_one_screen(command: tuple[str, ...]) -> None:
    parser = _sub(build_parser(), *command)
    assert len(_options(parser)) <= 15, _options(parser)


def test_each_experiment_subcommand_lists_only_its_own_options() -> None:
    parser = build_parser()
    run, rec, alpha, report = (_sub(parser, "experiment", n) for n in ("run", "recipes", "alpha", "report"))
    assert set(_options(report)) == {"--json", "--png", "--readme", "--interval"}
    assert "--reuse" not in _options(run) and "--recipes" not in _options(run) and "--trials" not in _options(run)
    assert "--png" not in _options(rec) and "--trials" not in _options(rec) and "--reuse" in _options(rec)
    assert "--task" not in _options(alpha) and "--trials" in _options(alpha)
