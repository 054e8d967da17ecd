import pytest
import torch

from anysafe_trl.checkpoints import CheckpointError, load_checkpoint, save_checkpoint


def _payload():
    return {"state": {"weight": torch.arange(256.0).reshape(16, 16)}, "step": 7}


def test_a_checkpoint_round_trips_with_its_kind(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", "demo", _payload())
    loaded = load_checkpoint(path, "demo")
    assert loaded["step"] == 7 and loaded["kind"] == "demo"
    torch.testing.assert_close(loaded["state"]["weight"], _payload()["state"]["weight"])


def test_every_flipped_byte_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", "demo", _payload())
    original = path.read_bytes()
    for offset in range(0, len(original), max(1, len(original) // 64)):
        corrupt = bytearray(original)
        corrupt[offset] ^= 0xFF
        path.write_bytes(bytes(corrupt))
        try:
            loaded = load_checkpoint(path, "demo")
        except CheckpointError:
            continue
        # A byte the loader never reads (zip padding) may change; the contents may not.
        torch.testing.assert_close(loaded["state"]["weight"], _payload()["state"]["weight"])
        assert loaded["step"] == 7


def test_changed_contents_are_refused_by_their_digest(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", "demo", _payload())
    sealed = torch.load(path, weights_only=True)
    data = bytearray(sealed["payload"])
    data[len(data) // 2] ^= 0x01
    torch.save({**sealed, "payload": bytes(data)}, path)
    with pytest.raises(CheckpointError, match="do not match the digest"):
        load_checkpoint(path, "demo")


def test_a_checkpoint_without_a_digest_is_refused_as_an_older_version(tmp_path):
    torch.save({"format": "anysafe_trl.checkpoint/1", "kind": "demo", "step": 1}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="older version .* no digest"):
        load_checkpoint(tmp_path / "c.pt", "demo")
    (tmp_path / "c.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "c.pt", "demo")
