"""Every stage config composes with Hydra from the installed package and builds its stage's schema; every option of
every config group (a YAML file, found where the stage's YAML looks for it) composes and sets what its file writes;
a stage's Hydra app writes its record inside the directory the run writes, and nothing under ./outputs."""

import os
import subprocess
import sys
from dataclasses import fields as dataclass_fields
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from fvla_rl.config import CONF_PACKAGE, compose_stage, conf_dir
from fvla_rl.models.gating import LETTERS

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
STAGES = sorted(p.stem for p in CONF.glob("*.yaml"))


def stage_yaml(stage: str) -> dict:
    return OmegaConf.to_container(OmegaConf.load(CONF / f"{stage}.yaml"))


def group_roots(stage: str) -> list[Path]:
    """Where the stage's groups are looked up: conf/ and the directories its YAML adds to the search path."""
    extra = stage_yaml(stage).get("hydra", {}).get("searchpath", [])
    assert all(s.startswith(f"pkg://{CONF_PACKAGE}.") for s in extra), extra
    return [CONF] + [CONF / s.removeprefix(f"pkg://{CONF_PACKAGE}.").replace(".", "/") for s in extra]


def stage_groups(stage: str) -> dict[str, str]:
    """group -> default option, as the stage's defaults list names them."""
    return {next(iter(d)): next(iter(d.values())) for d in stage_yaml(stage)["defaults"] if isinstance(d, dict)}


def group_options(stage: str, group: str) -> dict[str, Path]:
    """option -> its YAML file, over the stage's search path."""
    return {f.stem: f for root in group_roots(stage) for f in sorted((root / group).glob("*.yaml"))}


# every option of every group of every stage
OPTIONS = [
    (stage, group, option)
    for stage in STAGES
    for group in stage_groups(stage)
    for option in group_options(stage, group)
]


def test_the_installed_configs_are_the_repositorys():
    assert conf_dir().resolve() == (REPO / "conf").resolve() and STAGES


CANONICALISED = {("collect", "tasks")}  # the schema canonicalises task names (PickCube -> PickCube-v1)


@pytest.mark.parametrize("name", STAGES)
def test_stage_config_composes_into_its_schema_with_the_yaml_values(name):
    raw = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / f"{name}.yaml"))
    cfg = compose_stage(name)
    checked = [k for k in raw if k not in ("defaults", "hydra") and (name, k) not in CANONICALISED]
    assert checked
    for key in checked:
        assert getattr(cfg, key) == raw[key], key


@pytest.mark.parametrize("name", STAGES)
def test_every_value_a_stage_yaml_writes_is_its_schemas_default(name):
    """Each default has one source: the schema dataclass. A YAML line that differs from it (one edited without the
    other) fails here; the YAML files repeat defaults only to document them next to their options."""
    from dataclasses import MISSING, fields

    from fvla_rl.config import register_stage

    schema = register_stage(name)
    defaults = {
        f.name: f.default if f.default is not MISSING else f.default_factory()
        for f in fields(schema)
        if f.default is not MISSING or f.default_factory is not MISSING
    }
    raw = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / f"{name}.yaml"))
    differ = {
        k: (v, defaults.get(k, "<no such field>"))
        for k, v in raw.items()
        if k not in ("defaults", "hydra") and v != defaults.get(k)
    }
    assert not differ, f"conf/{name}.yaml differs from {schema.__name__}'s defaults (yaml, schema): {differ}"


# the options that are meant to be refused, with the message they give
REFUSED = {("pretrain", "ablation", "a"): "skip pretraining", ("pipeline", "model", "paper"): "vae_path"}


@pytest.mark.parametrize("stage,group,option", OPTIONS, ids=["-".join(o) for o in OPTIONS])
def test_every_group_option_composes_and_sets_the_fields_its_file_writes(stage, group, option):
    path = group_options(stage, group)[option]
    assert path.read_text().startswith("# @package _global_\n"), path  # its fields are the schema's, at the top level
    written = OmegaConf.to_container(OmegaConf.load(path)) or {}  # model=cpu writes nothing: the stage's YAML as it is
    if (stage, group, option) in REFUSED:
        with pytest.raises(ValueError, match=REFUSED[stage, group, option]):
            compose_stage(stage, [f"{group}={option}"])
        return
    cfg = compose_stage(stage, [f"{group}={option}"])
    for key, value in written.items():
        if (stage, key) == ("pipeline", "ablation"):  # the pipeline keeps the letter it passes on to pretrain
            value = LETTERS[value]
        assert _holds(getattr(cfg, key), value), (key, getattr(cfg, key), value)


def _holds(got, written) -> bool:
    """``got`` (a schema value) has what the YAML ``written`` sets; a node (``model: {name: paper}``) field by field."""
    if isinstance(written, dict):
        return all(_holds(getattr(got, k), v) for k, v in written.items())
    return got == written


def test_the_options_are_found_where_the_stages_look_and_each_default_exists():
    expected = {
        "collect": {"model"},
        "tokenizer": {"model", "recon_frame"},
        "pretrain": {"model", "head", "ablation", "recon_frame"},
        "align": {"model", "head"},
        "pipeline": {"model", "head", "ablation", "recon_frame"},
        "rl": {"model"},
        "evaluate": set(),
        "reference": set(),
    }
    assert {s: set(stage_groups(s)) for s in STAGES} == expected
    used = set()
    for stage in STAGES:
        defaults = stage_yaml(stage)["defaults"]
        # the schema, Hydra's output settings, this file's values, then the groups (which override the file's values)
        assert defaults[:3] == [f"{stage}_schema", "common/output", "_self_"], stage
        assert all(isinstance(d, dict) for d in defaults[3:]), stage
        for group, default in stage_groups(stage).items():
            options = group_options(stage, group)
            assert default in options, (stage, group, default)
            used |= {f.parent for f in options.values()}
            if group == "model":  # the CPU scale (the YAML's values) and the paper's
                assert set(options) == {"cpu", "paper"}, stage
    option_dirs = {f.parent for f in CONF.rglob("*.yaml") if f.parent != CONF and f.parent.name != "common"}
    assert option_dirs == used  # no option directory that no stage reads
    # the model options of pretrain and align are one directory, not two copies
    assert group_roots("pretrain") == group_roots("align") == [CONF, CONF / "pretrain_align"]


@pytest.mark.parametrize("stage", STAGES)
def test_a_field_named_like_a_group_is_set_from_the_command_line(stage):
    # Hydra reads `name=value` as a group choice wherever a group `name/` is on the stage's search path, so a schema
    # field of that name must be one of the stage's groups: otherwise `fvla pipeline ablation=c` fails with "Could not
    # override 'ablation'. No match in the defaults list" (the ablation launchers' first command did).
    from fvla_rl.config import register_stage

    visible = {d.name for root in group_roots(stage) for d in root.iterdir() if d.is_dir() and any(d.glob("*.yaml"))}
    named = {f.name for f in dataclass_fields(register_stage(stage))} & visible
    assert named <= set(stage_groups(stage)), (stage, sorted(named - set(stage_groups(stage))))
    for group in named:
        for option in group_options(stage, group):
            if (stage, group, option) not in REFUSED:
                compose_stage(stage, [f"{group}={option}"])  # composes (the values: the test above)


def test_the_paper_preset_carries_the_papers_training_values_and_the_command_line_wins():
    from fvla_rl.models.presets import get_preset

    for stage in ("pretrain", "align"):
        cfg = compose_stage(stage, ["model=paper"])
        assert (cfg.model.name, cfg.batch_size, cfg.lr, cfg.warmup_steps, cfg.horizon) == ("paper", 256, 1e-5, 5000, 17)
        assert compose_stage(stage, ["model=paper", "lr=2e-5"]).lr == 2e-5
        assert compose_stage(stage).batch_size < 256  # the CPU scale is the default
    preset = get_preset("paper")
    assert (preset.jvpm.head.horizon, preset.tokenizer.clip_frames, preset.resolution) == (16, 17, 224)
    assert compose_stage("collect", ["model=paper"]).resolution == 224
    assert compose_stage("tokenizer", ["model=paper"]).preset == "wan2.2"


def test_group_choices_combine_and_reach_the_schema():
    cfg = compose_stage("pretrain", ["head=oft", "ablation=c", "recon_frame=last", "model=paper"])
    assert (cfg.head, cfg.ablation, cfg.recon_frame, cfg.model.name) == ("oft", "split_no_gate", "last", "paper")
    assert compose_stage("pretrain", ["ablation=b"]).ablation == "motor_only"


def test_an_unknown_group_option_names_the_available_ones():
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match="oft") as e:
        compose_stage("pretrain", ["head=gr00t"])
    assert "flow" in str(e.value)


def test_collect_config_builds_and_validates():
    c = compose_stage("collect", ["tasks=[StackCube]", "workers=0"])
    assert c.tasks == ["StackCube-v1"] and c.workers == 0
    with pytest.raises(ValueError, match=">= 0"):
        type(c)(workers=-1)


def test_every_package_directory_is_listed_for_installation():
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "fvla_rl").rglob("__init__.py")}
    # conf/ installs as fvla_rl.conf; its option directories on a stage's search path (pkg://) are packages too
    confs = {".".join((CONF_PACKAGE, *p.parent.relative_to(CONF).parts)) for p in CONF.rglob("__init__.py")}
    assert found | confs == listed
    searched = {
        s.removeprefix("pkg://") for stage in STAGES for s in stage_yaml(stage).get("hydra", {}).get("searchpath", [])
    }
    assert searched <= confs


@pytest.mark.slow
def test_a_non_editable_install_finds_and_composes_every_stage_config(tmp_path):
    import shutil

    src, site = tmp_path / "src", tmp_path / "site"
    # a clean copy of the sources: an in-tree build/ would otherwise be left in the checkout (and reused)
    top = {".git", ".venv", "build", "runs", "data", "outputs"}
    shutil.copytree(
        REPO,
        src,
        ignore=lambda d, names: [
            n for n in names if (Path(d) == REPO and n in top) or n == "__pycache__" or n.endswith(".egg-info")
        ],
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(site),
            str(src),
        ],
        check=True,
        capture_output=True,
    )
    # every stage at its defaults, and with each option of its groups that is not refused (found on its search path)
    choices = [(name, []) for name in STAGES] + [
        (stage, [f"{group}={option}"]) for stage, group, option in OPTIONS if (stage, group, option) not in REFUSED
    ]
    code = f"""
import importlib, fvla_rl
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from fvla_rl.config import CONF_PACKAGE, register_stage
assert fvla_rl.__file__.startswith({str(site)!r}), fvla_rl.__file__
for name, overrides in {choices!r}:
    schema = register_stage(name)
    with initialize_config_module(CONF_PACKAGE, version_base="1.3"):
        schema(**OmegaConf.to_container(compose(name, overrides=overrides), resolve=True))
print("composed")
"""
    # from an empty directory, with only the installed copy on the path
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(site)},
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and "composed" in out.stdout, out.stderr[-2000:]


def test_run_stage_passes_its_argv_as_overrides_and_keeps_the_working_directory(tmp_path, monkeypatch):
    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["pytest", "workers=7"])  # must be ignored: argv is passed explicitly
    seen = []
    run_stage(
        "collect",
        lambda cfg: seen.append((cfg, os.getcwd(), list(sys.argv))),
        ["workers=0", "seed=5", "hydra.run.dir=run"],
    )
    cfg, cwd, argv = seen[0]
    assert (cfg.workers, cfg.seed, cwd) == (0, 5, str(tmp_path)) and len(
        list((tmp_path / "run" / ".hydra").glob("*/config.yaml"))
    ) == 1
    assert argv == ["pytest", "workers=0", "seed=5", "hydra.run.dir=run"] and sys.argv == [
        "pytest",
        "workers=7",
    ]  # restored


def test_run_stage_turns_a_user_error_into_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)

    def fail(cfg):
        raise FileNotFoundError("no such store: collect one first")

    with pytest.raises(SystemExit) as e:
        run_stage("collect", fail, ["hydra.run.dir=run"])
    assert e.value.code == 2 and capsys.readouterr().err.strip().endswith("error: no such store: collect one first")
    assert os.listdir(tmp_path) == []  # the run directory Hydra created for the refused run is removed again


def test_run_stage_exits_130_on_ctrl_c_and_keeps_the_record(tmp_path, monkeypatch, capsys):
    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)

    def interrupted(cfg):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        run_stage("pretrain", interrupted, [])
    assert e.value.code == 130 and "rerun the same command to continue" in capsys.readouterr().err
    assert list((tmp_path / "runs" / "pretrain" / "default" / ".hydra").glob("*/config.yaml"))


# where each stage's run writes (its schema's fields, with the overrides below): Hydra's record goes there too
RUN_DIRS = {
    "pretrain": "runs/pretrain/default",
    "align": "runs/align/default",
    "reference": "runs/reference/default",
    "evaluate": "runs/evaluate/default",
    "rl": "runs/rl/default",
    "pipeline": "runs/pipeline",
    "tokenizer": "data/store/tokenizer/compact",
    "collect": "data/store.collect",
}


@pytest.mark.parametrize("stage", STAGES)
def test_a_stage_writes_its_hydra_record_inside_the_directory_of_its_run_and_nothing_under_outputs(
    stage, tmp_path, monkeypatch
):
    from hydra.core.hydra_config import HydraConfig

    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)
    seen = []
    run_stage(stage, lambda cfg: seen.append(HydraConfig.get().runtime.output_dir), [])
    run = tmp_path / RUN_DIRS[stage]
    assert seen == [str(run)]
    (record,) = (run / ".hydra").iterdir()  # .hydra/<date>_<time>/
    assert {p.name for p in record.iterdir()} == {"config.yaml", "hydra.yaml", "overrides.yaml"}
    assert (run / f"{stage}.log").exists() and not (tmp_path / "outputs").exists()
    assert OmegaConf.load(record / "hydra.yaml").hydra.runtime.choices  # the group choices, e.g. model: cpu
    if stage == "collect":  # the store's directory gets no foreign file: a store is created only in an empty one
        assert not (tmp_path / "data" / "store").exists()


def test_the_run_directory_of_a_named_run_and_of_an_explicit_tokenizer_out(tmp_path, monkeypatch):
    from hydra.core.hydra_config import HydraConfig

    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)
    seen = []
    for stage, argv in (
        ("align", [f"run_root={tmp_path / 'r'}", "name=jvpm"]),
        ("tokenizer", ["out=tok"]),
        ("collect", ["store=data/s/"]),
        ("pipeline", ["root=p"]),
    ):
        run_stage(stage, lambda cfg: seen.append(HydraConfig.get().runtime.output_dir), argv)
    assert seen == [str(tmp_path / p) for p in ("r/align/jvpm", "tok", "data/s.collect", "p")]


def test_a_resumed_run_keeps_the_record_of_each_invocation_beside_the_run_directorys_own_files(tmp_path, monkeypatch):
    import time

    from fvla_rl.config import run_stage
    from fvla_rl.runs.rundir import RunDir, RunError

    monkeypatch.chdir(tmp_path)

    def train(cfg):  # what a training stage does with its run directory: create or resume, refuse another config
        RunDir(tmp_path / "runs" / "pretrain" / cfg.name, {"lr": cfg.lr, "steps": cfg.steps}).close()

    run_stage("pretrain", train, ["steps=4"])
    time.sleep(1.1)  # records are named by the second
    run_stage("pretrain", train, ["steps=8"])  # the resume that raises steps
    run = tmp_path / "runs" / "pretrain" / "default"
    records = sorted((run / ".hydra").iterdir())
    assert [OmegaConf.load(r / "overrides.yaml") for r in records] == [["steps=4"], ["steps=8"]]
    assert OmegaConf.load(records[0] / "config.yaml").steps == 4  # the config the run was started with
    with pytest.raises(SystemExit) as e:  # another lr: refused by the run directory, which Hydra did not create
        run_stage("pretrain", train, ["lr=0.1"])
    assert e.value.code == 2 and (run / "config.json").exists()
    with pytest.raises(RunError, match="another config"):
        RunDir(run, {"lr": 0.1, "steps": 8})


def test_a_refused_run_removes_the_directories_hydra_made_for_it_and_only_those(tmp_path, monkeypatch, capsys):
    from fvla_rl.config import run_stage
    from fvla_rl.stages.tokenizer import tokenizer_stage

    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    with pytest.raises(SystemExit) as e:  # a store that is not collected yet
        run_stage("tokenizer", tokenizer_stage, ["store=data/store"])
    assert e.value.code == 2 and "no episode store at data/store" in capsys.readouterr().err
    # Hydra made data/store/tokenizer/compact/ for the tokenizer's output: removed, so `fvla collect store=data/store`
    # finds no foreign files there; data/ was there before: kept
    assert os.listdir(tmp_path) == ["data"] and os.listdir(tmp_path / "data") == []


def test_under_torchrun_only_rank_0_writes_the_record(tmp_path, monkeypatch):
    from fvla_rl.config import run_stage

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RANK", "1")
    run_stage("pretrain", lambda cfg: None, [])
    assert not (tmp_path / "runs" / "pretrain" / "default" / ".hydra").exists()


def test_info_defaults_lists_the_group_choices(tmp_path):
    # in a process of its own: Hydra's --info sets the root logger to DEBUG on the stdout of the moment, for good
    out = subprocess.run(
        [sys.executable, "-m", "fvla_rl.cli", "pretrain", "--info", "defaults", "model=paper"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert all(c in out.stdout for c in ("model/paper", "head/flow", "ablation/d", "recon_frame/first")), out.stdout
    assert os.listdir(tmp_path) == []  # --info runs nothing and writes nothing
