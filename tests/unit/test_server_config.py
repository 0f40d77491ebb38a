"""Server settings: defaults, flags over RNDF_* variables, validation, tokens."""

from __future__ import annotations

from pathlib import Path

import pytest

from rndf_server.config import ServerConfig, bundled_model_dir, config_from_args
from rndf_server.errors import StartupError


def test_defaults():
    config = config_from_args([], environ={})
    assert config == ServerConfig()
    assert config.address == "127.0.0.1:50051" and config.metrics_port == 0
    assert config.max_message_bytes == 64 * 2**20
    assert config.resolved_model_dir == bundled_model_dir()
    assert bundled_model_dir().parts[-2:] == ("rndf", "models")


def test_flags_beat_environment_which_beats_defaults(tmp_path):
    env = {
        "RNDF_MAX_DELAY_US": "100",
        "RNDF_MAX_BATCH_SAMPLES": "1024",
        "RNDF_STRICT_JOINT_LIMITS": "yes",
        "RNDF_MODEL_DIR": str(tmp_path),
        "RNDF_GRACE_S": "2.5",
    }
    config = config_from_args(["--max-batch-samples", "512", "--no-strict-joint-limits"], environ=env)
    assert config.max_batch_samples == 512 and config.strict_joint_limits is False  # flags
    assert config.max_delay_us == 100 and config.grace_s == 2.5 and config.model_dir == tmp_path  # env
    assert config.device == "auto"  # default
    assert config.compute_path == "fast"
    assert config_from_args([], environ={"RNDF_COMPUTE_PATH": "eager"}).compute_path == "eager"
    assert config_from_args(["--compute-path", "eager"], environ={}).compute_path == "eager"
    assert config.compute_workers == 0 and ServerConfig(compute_workers=1).compute_workers == 1


def test_bad_values_name_the_setting():
    with pytest.raises(StartupError, match="RNDF_MAX_QUEUE_SAMPLES must be int"):
        config_from_args([], environ={"RNDF_MAX_QUEUE_SAMPLES": "lots"})
    with pytest.raises(StartupError, match="RNDF_REQUIRE_MODELS must be a boolean"):
        config_from_args([], environ={"RNDF_REQUIRE_MODELS": "maybe"})
    with pytest.raises(StartupError, match="device must be"):
        ServerConfig(device="tpu")
    with pytest.raises(StartupError, match="compute_workers must be >= 0"):
        ServerConfig(compute_workers=-1)
    with pytest.raises(StartupError, match="compute_path must be fast or eager"):
        ServerConfig(compute_path="onnx")
    with pytest.raises(StartupError, match="tls_cert and tls_key"):
        ServerConfig(tls_cert=Path("cert.pem"))
    with pytest.raises(StartupError, match="max_request_samples must be >= 1"):
        ServerConfig(max_request_samples=0)
    with pytest.raises(SystemExit):
        config_from_args(["--max-delay-us", "soon"], environ={})


def test_tokens_come_from_environment_and_file_and_stay_out_of_repr(tmp_path):
    token_file = tmp_path / "tokens"
    token_file.write_text("# one per line\nfrom-file\n\n")
    config = config_from_args(["--auth-token-file", str(token_file)], environ={"RNDF_AUTH_TOKENS": "a, b"})
    assert config.tokens() == {"a", "b", "from-file"}
    assert "from-file" not in repr(config) and "'a'" not in repr(config)
    assert config.public_dict()["auth_tokens"] == "<2 tokens>"
    token_file.write_text("\n")
    with pytest.raises(StartupError, match="holds no token"):
        ServerConfig(auth_token_file=token_file).tokens()
