"""config.load: a config file's get_config(arg) with "field=value" overrides typed like each
field's default, validated; bad overrides name the field. One loader for train.py, the paper
tables and the benchmarks."""
import math
import subprocess
import sys

import pytest

from configs import debug
from freqfm_jax import config as config_lib

DEBUG = "configs/debug.py"


def load(*overrides, path=DEBUG, arg=None):
    return config_lib.load(path, arg, overrides)


def test_no_override_is_the_config_files_own():
    assert load().to_dict() == debug.get_config().to_dict()
    cfg = load(path="configs/libero.py:temporal,pi05")
    assert (cfg.variant, cfg.model.backbone) == ("temporal", "pi05")
    assert load(path="configs/libero.py", arg="temporal,pi05").to_dict() == cfg.to_dict()


@pytest.mark.parametrize("text,value", [
    ("True", True), ("true", True), ("TRUE", True), ("1", True), ("yes", True), ("t", True),
    ("False", False), ("false", False), ("0", False), ("no", False), ("F", False)])
def test_bools(text, value):
    assert load(f"resume={text}").resume is value
    assert load("eval.final_episodes=0", f"train.export={text}").train.export is value


def test_ints_floats_and_strings():
    cfg = load("train.steps=70", "seed=3", "optim.lr=2e-3", "flow.rho=1", "train.workdir=a=b,c")
    assert cfg.train.steps == 70 and isinstance(cfg.train.steps, int) and cfg.seed == 3
    assert cfg.optim.lr == 2e-3 and cfg.flow.rho == 1.0 and isinstance(cfg.flow.rho, float)
    assert cfg.train.workdir == "a=b,c"  # a string field takes the text after the first '='
    assert load("sampling.beta=inf").sampling.beta == math.inf
    assert load("eval.guidance=").eval.guidance == ""


def test_nan_is_parsed_and_then_refused_by_validate():
    with pytest.raises(ValueError, match=r"sampling\.beta"):
        load("sampling.beta=nan")
    assert math.isnan(config_lib.parse_value("sampling.beta", "nan", 1.0))


@pytest.mark.parametrize("text,value", [
    ("0,4", (0, 4)), ("3", (3,)), ("(1, 2)", (1, 2)), ("[5]", (5,)), ("", ()), ("()", ())])
def test_int_tuples(text, value):
    assert load("eval.suites=spatial", f"eval.tasks={text}").eval.tasks == value


@pytest.mark.parametrize("text,value", [
    ("spatial", ("spatial",)), ("goal,spatial", ("goal", "spatial")),
    (" spatial , goal ", ("spatial", "goal")), ("'goal'", ("goal",)),
    ("('goal', 'spatial')", ("goal", "spatial"))])
def test_string_tuples(text, value):
    assert load(f"data.suites={text}").data.suites == value


def test_overrides_apply_in_order():
    assert load("train.steps=50", "train.steps=90").train.steps == 90


def test_the_loaded_config_is_locked():
    cfg = load()
    cfg.train.steps = 3  # fields change
    with pytest.raises(AttributeError):
        cfg.train.stepz = 3  # none is added


@pytest.mark.parametrize("override,message", [
    # fields that do not exist, and overrides that are not FIELD=VALUE
    ("train.stepz=3", r"^train\.stepz: unknown config field; train has ckpt_every, devices"),
    ("nope=1", r"^nope: unknown config field; the top level has data, eval"),
    ("seed.x=1", r"^seed\.x: unknown config field"),
    ("model=1", r"^model: a group of fields, not a value; set one of its fields \(backbone"),
    ("train.steps", r"^expected FIELD=VALUE, got 'train\.steps'"),
    ("=3", r"^expected FIELD=VALUE"),
    # values that do not parse as the field's type
    ("train.steps=1.5", r"^train\.steps=1\.5: invalid literal for int"),
    ("train.steps=ten", r"^train\.steps=ten: invalid literal"),
    ("resume=maybe", r"^resume=maybe: expected true or false, got 'maybe'"),
    ("train.export=", r"^train\.export=: expected true or false"),
    ("optim.lr=fast", r"^optim\.lr=fast: could not convert"),
])
def test_bad_overrides_fail_naming_the_field(override, message):
    with pytest.raises(config_lib.OverrideError, match=message):
        load(override)


def test_validate_runs_after_the_overrides():
    with pytest.raises(ValueError, match=r"config field 'flow\.rho'") as e:
        load("flow.rho=2")
    assert not isinstance(e.value, config_lib.OverrideError)
    with pytest.raises(ValueError, match=r"'eval\.final_episodes'"):
        load("train.export=False", path="configs/libero.py")  # the final evaluation needs it
    with pytest.raises(ValueError, match="unknown variant"):
        load(path="configs/libero.py:freqfm_v2")


def test_bad_files():
    with pytest.raises(ValueError, match=r"config file 'configs/nope\.py': no such file"):
        load(path="configs/nope.py")
    with pytest.raises(ValueError, match="defines no get_config"):
        load(path="configs/__init__.py")
    with pytest.raises(ValueError, match="an argument both after ':' and as arg"):
        load(path="configs/libero.py:temporal", arg="freqfm")


def test_bench_set_false_is_false():
    """bench/train_step.py's --set goes through config.load: "False" is False."""
    from bench import train_step

    args = train_step.parse_args(["--config", DEBUG, "--set", "train.export=False",
                                  "--set", "model.remat=dots"])
    cfg = train_step.variant_config(args, "temporal")
    assert cfg.train.export is False and cfg.model.remat == "dots"
    assert (cfg.variant, cfg.model.backbone) == ("temporal", "pi0")


def test_train_py_overrides_reach_the_config():
    """train.py's --config FILE:ARG and --config.FIELD=VALUE go through config.load."""
    probe = ("import sys, train; from absl import app\n"
             "def main(argv):\n"
             "    c = train._CONFIG.value\n"
             "    print(c.variant, c.train.steps, c.resume, c.train.export, c.eval.tasks)\n"
             "app.run(main, argv=['train.py', *sys.argv[1:]], flags_parser=train._parse_flags)\n")
    proc = subprocess.run(
        [sys.executable, "-c", probe, "--config", "configs/debug.py:temporal",
         "--config.train.steps=100", "--config.resume=True", "--config.train.export=False",
         "--config.eval.tasks", "0,4"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["temporal", "100", "True", "False", "(0,", "4)"]
    proc = subprocess.run(
        [sys.executable, "train.py", "--config", DEBUG, "--config.resume=maybe"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "--config.resume=maybe: expected true or false" in proc.stderr
