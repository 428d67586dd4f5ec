"""server/serving/cli.py: flags into EngineSettings and Limits."""

from pathlib import Path

import platformdirs
import pytest

from protocol.limits import Limits
from server.serving.cli import build_parser, main, parse_settings
from server.serving.settings import EngineSettings, auto_trainers, machine_memory, usable_cores


def test_defaults() -> None:
    settings = parse_settings([])
    assert isinstance(settings, EngineSettings)
    assert (settings.host, settings.port, settings.device) == ("127.0.0.1", 3000, "cpu")
    assert settings.verbose is False
    assert settings.state_dir == Path(platformdirs.user_data_dir("neurostudio-engine"))
    assert (settings.autosave_seconds, settings.no_save_buffer) == (30.0, False)
    assert settings.seed == 0 and settings.torch_threads == 1
    assert settings.limits == Limits()


def test_flags_map_into_settings() -> None:
    settings = parse_settings(
        [
            "--host",
            "0.0.0.0",
            "--port",
            "0",
            "--device",
            "cuda:1",
            "--verbose",
            "--state-dir",
            "/tmp/brains",
            "--seed",
            "7",
            "--torch-threads",
            "2",
        ]
    )
    assert (settings.host, settings.port, settings.device) == ("0.0.0.0", 0, "cuda:1")
    assert settings.verbose is True
    assert settings.state_dir == Path("/tmp/brains")
    assert (settings.seed, settings.torch_threads) == (7, 2)


def test_limit_flags_map_into_limits() -> None:
    values = {
        "max_payload_bytes": 1024,
        "max_image_bytes": 2048,
        "max_image_pixels": 4096,
        "max_events_per_second": 100,
        "max_calls_in_flight": 8,
        "max_queued_packets": 64,
        "max_queued_bytes": "1MiB",
        "max_status_brains_per_second": 50,
        "max_saves_per_second": 2,
        "max_loads_per_second": 3,
        "max_deletes_per_second": 4,
        "max_layers": 3,
        "max_nodes": 128,
        "max_buffer_size": 5000,
        "max_actions": 16,
        "max_observation_length": 32,
        "max_brains": 2,
        "max_instances": 5,
        "max_pending_rounds": 4,
        "lockstep_wait_ms": 500,
        "max_folded_batches": 3,
        "max_batch_size": 256,
        "max_epochs": 20,
        "max_parameters": 100000,
        "max_round_cost": 10**9,
        "max_replay_bytes": "512MiB",
        "memory_budget": "2GB",
    }
    assert set(values) == set(Limits.model_fields)
    argv = [part for name, v in values.items() for part in ("--" + name.replace("_", "-"), str(v))]
    limits = parse_settings(argv).limits
    sizes = {"max_replay_bytes": 512 * 2**20, "memory_budget": 2 * 10**9}  # units are read
    sizes["max_queued_bytes"] = 2**20
    assert limits.model_dump() == {**values, **sizes}


def test_the_memory_budget_defaults_to_a_quarter_of_the_machine() -> None:
    settings = parse_settings([])
    assert settings.limits.memory_budget == 0
    assert settings.effective_limits().memory_budget == machine_memory() // 4
    given = parse_settings(["--memory-budget", "1GiB"]).effective_limits()
    assert given.memory_budget == 2**30


@pytest.mark.parametrize(
    "argv",
    [
        ["--port", "70000"],
        ["--max-payload-bytes", "10"],
        ["--torch-threads", "0"],
        ["--trainer-niceness", "20"],
        ["--event-loop", "tokio"],
    ],
)
def test_out_of_range_values_exit_2_with_the_reason(argv, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("neurostudio-engine: ")
    assert argv[0].removeprefix("--").replace("-", "_") in err


def test_a_value_of_the_wrong_type_is_an_argparse_error(capsys) -> None:
    with pytest.raises(SystemExit) as caught:
        parse_settings(["--port", "three"])
    assert caught.value.code == 2
    assert "--port" in capsys.readouterr().err


def test_help_text_comes_from_the_field_descriptions(capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "100000")  # argparse wraps at the terminal's width: none here
    with pytest.raises(SystemExit) as caught:
        build_parser().parse_args(["--help"])
    assert caught.value.code == 0
    # One space between words, so a help text argparse moved to the flag's next line still
    # reads as "--flag METAVAR description".
    out = " ".join(capsys.readouterr().out.split())
    fields = {**EngineSettings.model_fields, **Limits.model_fields}
    del fields["limits"]  # a group of flags, not a flag
    for name, field in fields.items():
        flag = "--" + name.replace("_", "-")
        shown = flag if field.annotation is bool else f"{flag} {name.upper()}"
        description = " ".join(field.description.split())
        assert f"{shown} {description}" in out, name
    assert "(default: 1048576)" in out and "(default: 3000)" in out


def test_trainers_auto_leaves_a_core_to_answers_and_one_to_the_game() -> None:
    assert [auto_trainers(cores) for cores in (1, 2, 3, 4, 10, 64)] == [1, 1, 1, 2, 8, 8]
    assert parse_settings([]).trainers == "auto"
    assert parse_settings([]).trainer_count() == auto_trainers(usable_cores())
    assert parse_settings(["--trainers", "3"]).trainer_count() == 3
    for bad in ("0", "65", "many"):
        with pytest.raises(ValueError, match="trainers"):
            parse_settings(["--trainers", bad])


def test_usable_cores_keeps_to_a_containers_cpu_quota(monkeypatch, tmp_path) -> None:
    from server.serving import settings as module

    real = Path.read_text

    def quota(path, *args, **kwargs):
        if str(path) == "/sys/fs/cgroup/cpu.max":
            return "150000 100000\n"  # 1.5 CPUs: a pod of --cpus 1.5
        return real(path, *args, **kwargs)

    monkeypatch.setattr(module.os, "sched_getaffinity", lambda _: set(range(32)), raising=False)
    monkeypatch.setattr(Path, "read_text", quota)
    assert module.usable_cores() == 1
