"""The keyword options are defined once (crates/pcam-py/src/settings.rs): the stubs name the same
keywords with the same defaults, and register, register_many and Model.register accept exactly
them, convert them alike and refuse any other keyword."""

import ast
import sys

import numpy as np
import pytest

import pcam
from pcam import _pcam
from conftest import NUM_POINTS, REPO, absent, same_result

STUB = REPO / "crates" / "pcam-py" / "python" / "pcam" / "_pcam.pyi"

#: The three entry points, each called the same way: (pair, model, **options).
CALLS = {
    "register": lambda pair, model, **kw: pcam.register(*pair, model=model, **kw),
    "register_many": lambda pair, model, **kw: pcam.register_many([pair], model=model, **kw)[0],
    "Model.register": lambda pair, model, **kw: model.register(*pair, **kw),
}
#: Keyword-only parameters of the stubs that are not options.
OWN = {"register": {"model"}, "register_many": {"threads", "return_exceptions", "model"},
       "Model.register": set(), "_batch_settings_record": set()}


def stub_functions():
    """{name: [FunctionDef, ...]} of the stub (overloads give several), methods as Class.name."""
    tree = ast.parse(STUB.read_text(encoding="utf-8"))
    out = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            out.setdefault(node.name, []).append(node)
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef):
                    out.setdefault(f"{node.name}.{item.name}", []).append(item)
    return out


def stub_options(fn, own):
    """The (keyword, default) pairs of a stub's keyword-only parameters, less its own."""
    args = fn.args
    pairs = []
    for arg, default in zip(args.kwonlyargs, args.kw_defaults):
        if arg.arg in own:
            continue
        assert default is not None, f"{fn.name}: option {arg.arg} has no default in the stub"
        pairs.append((arg.arg, ast.literal_eval(default)))
    return pairs


def test_the_stubs_name_the_runtime_options_with_their_defaults():
    runtime = list(_pcam._OPTION_DEFAULTS.items())
    assert [k for k, _ in runtime][:3] == ["voxel", "num_points", "map"]
    functions = stub_functions()
    checked = 0
    for name, own in OWN.items():
        for fn in functions[name]:
            assert stub_options(fn, own) == runtime, name
            checked += 1
    assert checked == 5  # register, register_many (two overloads), Model.register, the record


def test_every_stub_keyword_is_accepted_by_all_three(model, source, target):
    (register,) = stub_functions()["register"]
    keywords = dict(stub_options(register, OWN["register"]))
    assert keywords == _pcam._OPTION_DEFAULTS
    pair = (source, target)
    for name, call in CALLS.items():
        # Every keyword at its default, with max_points=0: refused by validation, which only
        # runs once every keyword was taken (an unknown one is a TypeError before it).
        with pytest.raises(pcam.InvalidOptionError) as e:
            call(pair, model, **dict(keywords, max_points=0))
        assert e.value.name == "max_points", name
        for keyword, default in keywords.items():
            with pytest.raises(pcam.InvalidOptionError):
                call(pair, model, **{keyword: default, "max_points": 0})


def test_the_three_convert_the_options_alike(model, source, target):
    options = dict(num_points=NUM_POINTS, seed=7, voxel=0.002, map="sparse", refine="icp",
                   icp_distance=0.01, fitness_distance=0.02, center=True, top_n=200,
                   rotation_search="none", units="metric", threshold=None, safeguard=None,
                   precision="f32", max_points=1_000_000, fine=True,
                   sensors_at_origin=False, reverse_check=False)
    assert set(options) == set(_pcam._OPTION_DEFAULTS)
    results = {name: call((source, target), model, **options) for name, call in CALLS.items()}
    first = results["register"]
    assert first.seed == 7 and first.map == "sparse" and first.refinement == "icp"
    assert first.to_dict()["options"]["max_points"] == 1_000_000
    for name, reg in results.items():
        same_result(first, reg)
        assert reg.to_dict()["applied"] == first.to_dict()["applied"], name


def test_an_unknown_keyword_is_refused_by_all_three(model, source, target):
    for name, call in CALLS.items():
        with pytest.raises(TypeError, match=r"unexpected keyword argument 'bogus'") as e:
            call((source, target), model, bogus=1)
        message = str(e.value)
        assert message.startswith(f"{name}() got an unexpected keyword argument"), message
        for keyword in _pcam._OPTION_DEFAULTS:
            assert keyword in message, (name, message)
        assert not isinstance(e.value, pcam.PcamError)
    with pytest.raises(TypeError, match="unexpected keyword argument 'model'"):
        model.register(source, target, model=model)
    with pytest.raises(TypeError, match="unexpected keyword argument 'threads'"):
        pcam.register(source, target, threads=2, model=model)


def test_a_wrong_type_is_the_conversion_error_noted_with_the_keyword(model, source, target):
    cases = [("num_points", "many", TypeError), ("voxel", "x", TypeError),
             ("center", 1, TypeError), ("map", 3, TypeError), ("seed", None, TypeError),
             ("num_points", 2**70, OverflowError)]
    for name, call in CALLS.items():
        for keyword, value, exc in cases:
            with pytest.raises(exc) as e:
                call((source, target), model, **{keyword: value})
            assert not isinstance(e.value, pcam.PcamError)
            if sys.version_info >= (3, 11):
                assert f"while processing '{keyword}'" in e.value.__notes__, (name, keyword)


def test_options_stay_keyword_only(model, source, target):
    with pytest.raises(TypeError, match="positional"):
        pcam.register(source, target, None, model=model)
    with pytest.raises(TypeError, match="positional"):
        model.register(source, target, 0.05)


def test_precision_bf16_follows_f32_or_is_refused(source, target):
    """The bundled model, exact path: bf16 (AMX or AVX512-BF16) within 0.05° of f32 where the
    CPU has it; otherwise an InvalidOptionError naming ``precision`` (and the test reports the
    bf16 part absent: a skip, or in CI a failure unless PCAM_ABSENT names bf16)."""
    kw = dict(units="metric", rotation_search="none", num_points=512)
    a = pcam.register(source, target, precision="f32", **kw)
    applied = {x["name"]: x for x in a.to_dict()["applied"]}
    assert applied["precision"]["value"] == "f32" and applied["precision"]["origin"] == "explicit"
    try:
        b = pcam.register(source, target, precision="bf16", **kw)
    except pcam.InvalidOptionError as e:
        assert e.name == "precision" and "BF16" in str(e)
        absent("bf16", "this CPU has no AVX512-BF16: the refusal was checked, the bf16 run was not")
    assert {x["name"]: x for x in b.to_dict()["applied"]}["precision"]["value"] == "bf16"
    ra, rb = a.target_from_source[:3, :3], b.target_from_source[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(ra.T @ rb) - 1) / 2, -1, 1)))
    assert angle < 0.05
    assert not np.array_equal(a.weights_raw, b.weights_raw)
    with pytest.raises(pcam.InvalidOptionError):
        pcam.register(source, target, precision="f16", **kw)


def test_the_stubs_and_the_command_list_the_cores_setting_values():
    """The names a setting takes come from the core (``_SETTING_VALUES``): every ``Literal`` of
    the stubs for that setting, and ``python -m pcam``'s choices, list exactly those."""
    import argparse
    import re
    from pcam import cli

    values = _pcam._SETTING_VALUES
    assert set(values) == {"map", "refine", "rotation_search", "units", "precision"}
    text = STUB.read_text()
    aliases = {"map": "_MapName", "refine": "_RefineName"}
    for setting, names in values.items():
        if setting in aliases:
            literals = re.findall(rf"^{aliases[setting]} = Literal\[([^\]]*)\]", text, re.M)
        else:
            literals = re.findall(rf"\b{setting}: Optional\[Literal\[([^\]]*)\]\]", text)
        assert literals, f"no Literal for {setting} in the stubs"
        for lit in literals:
            assert [s.strip().strip('"') for s in lit.split(",")] == names, (setting, lit)
    batch = next(a for a in cli.build_parser()._actions
                 if isinstance(a, argparse._SubParsersAction)).choices["batch"]
    for setting, names in values.items():
        flag = "--" + setting.replace("_", "-")
        action = next(a for a in batch._actions if flag in a.option_strings)
        assert list(action.choices) == names, setting
