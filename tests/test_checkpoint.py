"""safetensors checkpoints: round trip, no silent overwrite, clear errors."""
import pytest
import torch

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
