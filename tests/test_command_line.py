"""Every script reads one command line, nanoGPT's --key=value (sample.parse_config): the same types, the
same errors that list the valid keys, --flag for a bool and --help that prints the script's config block."""
import importlib.util
import os

import pytest

import train
from conftest import ROOT
from sample import parse_config
import sample


def figures():
    spec = importlib.util.spec_from_file_location("figures", os.path.join(ROOT, "docs", "figures.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def train_main(argv):
    config = {k: getattr(train, k) for k in train.CONFIG_KEYS}
    train.configure(config, argv, train.MODEL_KEYS)


MAINS = {"train.py": train_main, "sample.py": sample.main,
         "docs/figures.py": lambda argv: figures().main(argv)}


def test_values_take_the_type_of_their_default():
    config = {"steps": 10, "lr": 1e-3, "name": "out", "flag": False, "maybe": None, "seeds": "0,1,2"}
    given = parse_config(config, ["--steps=20", "--lr=1", "--name=runs/a", "--flag", "--maybe=(1, 2)",
                                  "--seeds=0,1"])
    assert config == {"steps": 20, "lr": 1.0, "name": "runs/a", "flag": True, "maybe": (1, 2), "seeds": "0,1"}
    assert type(config["lr"]) is float and given == {k: config[k] for k in given} and len(given) == 6
    parse_config(config, ["--name='quoted'", "--seeds=3", "--flag=False"])
    assert config["name"] == "quoted" and config["seeds"] == "3" and config["flag"] is False


def test_extra_keys_are_returned_not_set():
    config = {"steps": 10}
    assert parse_config(config, ["--d_model=64"], extra={"d_model": 32}) == {"d_model": 64}
    assert config == {"steps": 10}


@pytest.mark.parametrize("script", sorted(MAINS))
@pytest.mark.parametrize("arg,message,lists_keys", [("--bogus=1", "unknown config key 'bogus'", True),
                                                    ("--world detour", "use --key=value", True),
                                                    ("--latency=soon", "expects int", False)])
def test_every_script_refuses_bad_arguments_alike(script, arg, message, lists_keys):
    if script == "train.py" and arg.startswith("--latency"):
        arg = "--max_iters=soon"
    with pytest.raises(SystemExit) as e:
        MAINS[script](arg.split(" "))
    assert message in str(e.value), str(e.value)
    assert ("Valid keys: " in str(e.value)) == lists_keys and ("world" in str(e.value)) == lists_keys


@pytest.mark.parametrize("script", sorted(MAINS))
def test_help_prints_the_docstring_and_the_config_block(script, capsys):
    with pytest.raises(SystemExit) as e:
        MAINS[script](["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "# ---- config" in out and "python " + script in out
    assert ("max_iters = 3600" in out) == (script == "train.py")
