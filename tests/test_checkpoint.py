"""safetensors checkpoints: round trip, no silent overwrite, clear errors."""
import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import aauformer as a


def test_round_trip_gives_identical_outputs(tmp_path, rng):
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), skips=2).eval()
    path = a.save_checkpoint(model, tmp_path / "m.safetensors")
    loaded = a.load_checkpoint(path).eval()
    assert loaded.cfg == model.cfg
    left, right = (torch.randn(1, 3, 32, 48, generator=rng) for _ in range(2))
    with torch.no_grad():
        torch.testing.assert_close(loaded(left, right, 2)["disp"], model(left, right, 2)["disp"], rtol=0, atol=0)


def test_refuses_to_overwrite(tmp_path):
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8))
    path = a.save_checkpoint(model, tmp_path / "m.safetensors")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        a.save_checkpoint(model, path)
    a.save_checkpoint(model, path, overwrite=True)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        a.load_checkpoint(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        a.load_checkpoint(bad)
    with pytest.raises(ValueError, match="unknown AAUformerConfig field"):
        a.load_checkpoint(a.save_checkpoint(a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8)),
                                            tmp_path / "ok.safetensors"), colour="red")


def test_a_checkpoint_inconsistent_with_itself_is_named_as_such(tmp_path):
    """Weights that do not fit the file's own config, or a config that does not parse, are the
    file's fault: the error names the file and says so (not an override, none was given)."""
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), backend="torch")
    path = a.save_checkpoint(model, tmp_path / "ok.safetensors")
    tensors = load_file(path)
    with safe_open(path, framework="pt") as f:
        meta = f.metadata()
    tensors.pop(sorted(tensors)[0])
    save_file(tensors, tmp_path / "missing.safetensors", metadata=meta)
    for overrides in ({}, {"backend": None}):  # the tools always pass a backend
        with pytest.raises(ValueError, match="missing.safetensors: its weights do not match the model its own "
                                             "config describes: .*Missing key"):
            a.load_checkpoint(tmp_path / "missing.safetensors", **overrides)
    with pytest.raises(ValueError, match=r"the override\(s\) \{'embed_dim': 32\} change the model's weights"):
        a.load_checkpoint(path, embed_dim=32, backend=None)
    save_file(load_file(path), tmp_path / "json.safetensors", metadata={**meta, "aauformer_config": "{embed_dim: 16"})
    with pytest.raises(ValueError, match="json.safetensors has an unreadable AAUformer config"):
        a.load_checkpoint(tmp_path / "json.safetensors")
    config = json.loads(meta["aauformer_config"]) | {"embed_dim": "16"}
    save_file(load_file(path), tmp_path / "type.safetensors", metadata={**meta, "aauformer_config": json.dumps(config)})
    with pytest.raises(ValueError, match="type.safetensors has an unreadable AAUformer config: embed_dim must be an "
                                         "integer, got '16'"):
        a.load_checkpoint(tmp_path / "type.safetensors")
