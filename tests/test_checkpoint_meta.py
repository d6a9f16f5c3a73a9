"""Checkpoint metadata written by hand: every field damaged in turn, unknown keys from a newer
version, and weights that do not fit, each with the one-line error it must give."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import TINY_CLVIT
from safetensors.torch import save_file
from torch import nn

from clvit import __version__
from clvit.checkpoint import (
    META_KEY,
    ModelMeta,
    load_model,
    load_weights,
    read_meta,
    read_safetensors,
    save_checkpoint,
)
from clvit.errors import ClvitError

GOOD = {
    "model": "clvit-light",
    "width": 320,
    "height": 180,
    "mean": [0.5, 0.4, 0.3],
    "std": [0.2, 0.25, 0.3],
    "threshold": 0.35,
    "version": "0.0.9",
    "model_kwargs": {"n_maps": 16},
    "extra": {"epoch": 3},
}


def write(tmp_path, header_json: str | None, name="w.safetensors"):
    path = tmp_path / name
    save_file({"x": torch.zeros(2)}, str(path), metadata=None if header_json is None else {META_KEY: header_json})
    return path


def test_hand_written_metadata_is_read_field_by_field(tmp_path):
    meta = read_meta(write(tmp_path, json.dumps(GOOD)))
    assert meta == ModelMeta(
        model="clvit-light",
        width=320,
        height=180,
        mean=(0.5, 0.4, 0.3),
        std=(0.2, 0.25, 0.3),
        threshold=0.35,
        version="0.0.9",
        model_kwargs={"n_maps": 16},
        extra={"epoch": 3},
    )
    assert isinstance(meta.mean, tuple) and isinstance(meta.std, tuple)


def test_defaults_are_the_papers_input_and_this_version():
    meta = ModelMeta(model="x")
    assert (meta.width, meta.height, meta.threshold, meta.version) == (960, 540, 0.5, __version__)
    assert meta.mean == pytest.approx((0.485, 0.456, 0.406)) and meta.std == pytest.approx((0.229, 0.224, 0.225))
    assert json.loads(meta.to_json()) == {
        "model": "x",
        "width": 960,
        "height": 540,
        "mean": list(meta.mean),
        "std": list(meta.std),
        "threshold": 0.5,
        "version": __version__,
        "model_kwargs": {},
        "extra": {},
    }


def test_unknown_keys_from_a_newer_version_are_dropped(tmp_path):
    header = dict(GOOD, calibration={"fx": 500}, new_flag=True)
    assert read_meta(write(tmp_path, json.dumps(header))) == read_meta(
        write(tmp_path, json.dumps(GOOD), "g.safetensors")
    )


DAMAGE = [
    ("model", None),
    ("model", 3),
    ("model", ""),
    ("width", "960"),
    ("width", 0),
    ("width", -5),
    ("width", 9.5),
    ("width", True),
    ("height", None),
    ("height", 0),
    ("mean", [0.5, 0.5]),
    ("mean", ["a", 0.1, 0.1]),
    ("mean", 0.5),
    ("std", [0.2, 0.2, 0.0]),
    ("std", {"r": 1}),
    ("threshold", 1.5),
    ("threshold", -0.1),
    ("threshold", "0.5"),
    ("threshold", None),
    ("version", 1),
    ("model_kwargs", [1]),
    ("model_kwargs", "n_maps=16"),
    ("extra", 5),
]


@pytest.mark.parametrize("field,value", DAMAGE, ids=[f"{f}={v!r}" for f, v in DAMAGE])
def test_each_damaged_field_is_a_one_line_error_naming_file_and_field(tmp_path, field, value):
    path = write(tmp_path, json.dumps(dict(GOOD, **{field: value})))
    with pytest.raises(ClvitError) as caught:
        read_meta(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: damaged clvit metadata") and field in message and "\n" not in message


@pytest.mark.parametrize("missing", ["model", "mean", "std"])
def test_a_missing_required_field_is_damage(tmp_path, missing):
    header = {k: v for k, v in GOOD.items() if k != missing}
    with pytest.raises(ClvitError, match="damaged clvit metadata"):
        read_meta(write(tmp_path, json.dumps(header)))


@pytest.mark.parametrize("text", ["[1, 2, 3]", '"clvit-light"', "null"])
def test_metadata_that_is_not_a_json_object_is_damage(tmp_path, text):
    with pytest.raises(ClvitError, match=r"damaged clvit metadata \(Input should be an object\)$"):
        read_meta(write(tmp_path, text))
    with pytest.raises(ClvitError, match=r"damaged clvit metadata"):
        read_meta(write(tmp_path, "{not json", "broken.safetensors"))


def test_the_bounds_of_sizes_and_threshold(tmp_path):
    """Sides 16..8192 px (what parse_size allows); a threshold strictly inside (0, 1)."""
    meta = read_meta(write(tmp_path, json.dumps(dict(GOOD, width=16, height=8192, threshold=0.999))))
    assert (meta.width, meta.height, meta.threshold) == (16, 8192, 0.999)
    for i, bad in enumerate((dict(width=15), dict(height=8193), dict(threshold=0), dict(threshold=1.0))):
        with pytest.raises(ClvitError, match="damaged clvit metadata"):
            read_meta(write(tmp_path, json.dumps(dict(GOOD, **bad)), f"b{i}.safetensors"))


def test_a_file_without_clvit_metadata(tmp_path):
    path = write(tmp_path, None)
    tensors, header = read_safetensors(path)
    assert header == {} and list(tensors) == ["x"] and torch.equal(tensors["x"], torch.zeros(2))
    with pytest.raises(ClvitError, match=r"not a clvit checkpoint \(no 'clvit' metadata\)"):
        read_meta(path)


def test_missing_and_unreadable_files_in_read_safetensors(tmp_path):
    with pytest.raises(ClvitError, match=r"nope.safetensors: no such weights file"):
        read_safetensors(tmp_path / "nope.safetensors")
    (tmp_path / "folder.safetensors").mkdir()
    with pytest.raises(ClvitError, match="no such weights file"):
        read_safetensors(tmp_path / "folder.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{bad json")
    with pytest.raises(ClvitError, match=r"bad.safetensors: not a readable .safetensors checkpoint \(") as caught:
        read_safetensors(tmp_path / "bad.safetensors")
    message = str(caught.value)
    assert "\n" not in message and not message.endswith("(None)") and len(message.split("(", 1)[1]) > 5


class Two(nn.Module):
    def __init__(self, n=3):
        super().__init__()
        self.a = nn.Linear(2, n)
        self.b = nn.Linear(n, 1)


def test_save_unwraps_a_wrapped_model_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = Two()
    wrapper = nn.Module()
    wrapper.module = model  # the shape of DistributedDataParallel
    path = save_checkpoint(tmp_path / "two.safetensors", wrapper, ModelMeta(model="two"))
    tensors, header = read_safetensors(path)
    assert sorted(tensors) == ["a.bias", "a.weight", "b.bias", "b.weight"]
    assert json.loads(header[META_KEY])["model"] == "two"
    fresh = Two()
    load_weights(fresh, tensors, path)
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k


def test_load_model_names_the_file_whose_weights_do_not_fit(tmp_path):
    path = save_checkpoint(
        tmp_path / "other.safetensors", Two(), ModelMeta(model="clvit-light", model_kwargs=TINY_CLVIT)
    )
    with pytest.raises(ClvitError, match=r"other.safetensors: weights do not fit model"):
        load_model(path)


def test_weights_that_do_not_fit_say_how(tmp_path):
    path = tmp_path / "w.safetensors"
    good = Two().state_dict()
    with pytest.raises(
        ClvitError,
        match=r"w.safetensors: weights do not fit model \(missing 'b.bias'; "
        r"1 missing, 0 unexpected, 0 mis-shaped tensors\)",
    ):
        load_weights(Two(), {k: v for k, v in good.items() if k != "b.bias"}, path)
    with pytest.raises(ClvitError, match=r"\(unexpected 'c'; 0 missing, 1 unexpected, 0 mis-shaped"):
        load_weights(Two(), dict(good, c=torch.zeros(1)), path)
    with pytest.raises(ClvitError, match=r"\(shape of 'a.weight'; 0 missing, 0 unexpected, 3 mis-shaped"):
        load_weights(Two(), Two(n=4).state_dict() | {"b.bias": good["b.bias"]}, path)
    with pytest.raises(ClvitError, match=r"\(missing 'a.bias'; 2 missing, 1 unexpected, 0 mis-shaped"):
        load_weights(Two(), {"a.weight": good["a.weight"], "b.weight": good["b.weight"], "z": torch.ones(1)}, path)


@pytest.mark.parametrize(
    "damage,problem",
    [
        # "<field>: <pydantic's message> (got <the value, repr, cut at 40 characters>)"
        (dict(width=0), "width: Input should be greater than or equal to 16 (got 0)"),
        (dict(mean=[0.5, 0.4, 7.0]), "mean.2: Input should be less than or equal to 1 (got 7.0)"),
        (dict(version="v" * 300), "version: String should have at most 200 characters (got '" + "v" * 36 + "...)"),
        (dict(model_kwargs={"n_maps": {"x": 1}}), "model_kwargs.n_maps: Input should be a valid"),
    ],
)
def test_the_damaged_field_is_named_with_its_value(tmp_path, damage, problem):
    with pytest.raises(ClvitError) as caught:
        read_meta(write(tmp_path, json.dumps(dict(GOOD, **damage))))
    message = str(caught.value)
    assert message.startswith(f"{tmp_path / 'w.safetensors'}: damaged clvit metadata ({problem}")
    assert message.endswith(")") and "\n" not in message


def test_a_header_whose_problem_has_no_field_says_so_without_a_value(tmp_path):
    with pytest.raises(ClvitError) as caught:
        read_meta(write(tmp_path, "[1, 2]"))
    assert str(caught.value) == f"{tmp_path / 'w.safetensors'}: damaged clvit metadata (Input should be an object)"


# --- check_model, with a registered toy whose parameter count is known by hand ----------------


@pytest.fixture()
def toy(monkeypatch):
    """'toy': Conv2d(3, 1, k) + its bias = 3 k^2 + 1 parameters; runs on inputs of at least k x k."""
    from clvit.models import _registry

    def make(pretrained=None, k=2):
        return nn.Conv2d(3, 1, k)

    monkeypatch.setitem(_registry._MODELS, "toy", make)
    return "toy"


def test_check_model_counts_parameters_on_the_meta_device(toy):
    from clvit.checkpoint import check_model

    assert check_model(toy, {}, (16, 16), "x") == 3 * 2 * 2 + 1
    assert check_model(toy, {"k": 5}, (5, 5), "x") == 3 * 5 * 5 + 1  # exactly the smallest input


def test_check_model_refuses_a_model_over_the_parameter_limit(toy, monkeypatch):
    import clvit.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "MAX_MODEL_PARAMETERS", 76)  # k = 5: 76, allowed; k = 6: 109
    assert checkpoint.check_model(toy, {"k": 5}, (16, 16), "w.safetensors") == 76
    with pytest.raises(ClvitError) as e:
        checkpoint.check_model(toy, {"k": 6}, (16, 16), "w.safetensors")
    assert str(e.value) == 'w.safetensors: model_kwargs {"k": 6} make toy 109 parameters (at most 76)'
    monkeypatch.setattr(checkpoint, "MAX_MODEL_PARAMETERS", 1000)
    with pytest.raises(ClvitError, match=r"make toy 1,201 parameters \(at most 1,000\)$"):
        checkpoint.check_model(toy, {"k": 20}, (32, 32), "w")  # 3 * 400 + 1


def test_check_model_names_what_cannot_be_built_or_run(toy):
    from clvit.checkpoint import check_model

    with pytest.raises(ClvitError) as e:
        check_model(toy, {"k": 4}, (3, 20), "w.safetensors")  # 3 px wide, a 4 px kernel
    message = str(e.value)
    assert message.startswith(
        "w.safetensors: model 'toy' with model_kwargs {\"k\": 4} cannot be built or run at 3x20 (RuntimeError: "
    )
    assert message.endswith(")") and "\n" not in message
    with pytest.raises(ClvitError) as e:
        check_model(toy, {"size": 1}, (16, 16), "w")
    assert str(e.value).startswith(
        "w: model 'toy' with model_kwargs {\"size\": 1} cannot be built or run at 16x16 (TypeError: "
    )
    assert "unexpected keyword argument 'size'" in str(e.value)
    with pytest.raises(ClvitError) as e:
        check_model("no-such-model", {}, (16, 16), "w")
    assert str(e.value).startswith("w: unknown model 'no-such-model'; choose one of: ")


def test_check_model_allocates_nothing_and_detail_is_cut_to_one_line(toy, monkeypatch):
    from clvit.checkpoint import check_model
    from clvit.models import _registry

    made = []

    def loud(pretrained=None):
        made.append(nn.Linear(2, 2))
        raise ValueError("first line " + "x" * 300 + "\nsecond line")

    monkeypatch.setitem(_registry._MODELS, "loud", loud)
    with pytest.raises(ClvitError) as e:
        check_model("loud", {}, (16, 16), "w")
    detail = str(e.value).split("(ValueError: ", 1)[1]
    assert detail == ("first line " + "x" * 300)[:200] + ")"
    assert made[0].weight.device.type == "meta"  # built under torch.device("meta")

    def silent(pretrained=None):
        raise ValueError()

    monkeypatch.setitem(_registry._MODELS, "silent", silent)
    with pytest.raises(ClvitError, match=r"at 16x16 \(ValueError: ValueError\)$"):
        check_model("silent", {}, (16, 16), "w")


def test_check_model_runs_the_model_once_in_eval_mode_without_warnings(toy, monkeypatch, recwarn):
    from clvit.checkpoint import check_model
    from clvit.models import _registry

    seen = []

    class Probe(nn.Module):
        def forward(self, x):
            seen.append((self.training, tuple(x.shape)))
            import warnings

            warnings.warn("noise from the model", stacklevel=2)
            return x

    monkeypatch.setitem(_registry._MODELS, "probe", lambda pretrained=None: Probe())
    assert check_model("probe", {}, (40, 24), "w") == 0
    assert seen == [(False, (1, 3, 24, 40))]  # (batch, RGB, height, width)
    assert not [w for w in recwarn if "noise" in str(w.message)]


@pytest.mark.parametrize(
    "width,shown",
    [
        ("x" * 38, "'" + "x" * 38 + "'"),  # its repr is 40 characters: shown whole
        ("x" * 39, "'" + "x" * 36 + "..."),  # 41: cut to 37 and "..."
    ],
)
def test_the_value_in_a_damage_message_is_cut_after_40_characters(tmp_path, width, shown):
    path = write(tmp_path, json.dumps(dict(GOOD, width=width)))
    with pytest.raises(ClvitError) as caught:
        read_meta(path)
    assert str(caught.value) == f"{path}: damaged clvit metadata (width: Input should be a valid integer (got {shown}))"


def test_a_model_kwargs_value_of_no_json_scalar_kind_names_field_and_key_only(tmp_path):
    path = write(tmp_path, json.dumps(dict(GOOD, model_kwargs={"n_maps": [1, {"deep": 2}]})))
    with pytest.raises(ClvitError) as caught:
        read_meta(path)
    assert str(caught.value).startswith(f"{path}: damaged clvit metadata (model_kwargs.n_maps: Input should be ")


def test_errors_about_the_file_name_it(tmp_path):
    path = write(tmp_path, None, "plain.safetensors")
    with pytest.raises(ClvitError) as caught:
        read_meta(path)
    assert str(caught.value) == f"{path}: not a clvit checkpoint (no 'clvit' metadata)"
    path = save_checkpoint(tmp_path / "two.safetensors", Two(), ModelMeta(model="clvit-light"))
    with pytest.raises(ClvitError) as caught:
        load_model(path, expect_model="clvit-base")
    assert str(caught.value) == f"{path}: checkpoint is of model 'clvit-light', not 'clvit-base'"


def test_load_model_puts_the_model_on_the_device_asked_for(tmp_path, toy):
    model = nn.Conv2d(3, 1, 2)
    path = save_checkpoint(tmp_path / "toy.safetensors", model, ModelMeta(model=toy, width=16, height=16))
    loaded, meta = load_model(path, device="meta")  # no GPU needed to see that the device is used
    assert meta.model == "toy" and {p.device.type for p in loaded.parameters()} == {"meta"}
    assert not loaded.training
    loaded, _ = load_model(path)
    assert torch.equal(loaded.weight, model.weight) and loaded.weight.device.type == "cpu"
