"""docker-compose.yml: valid, complete, every command one that paintlab has, no secret with a default.

There is no Docker engine here, so the containers are not started; what can be checked
without one is: the file validates against the Compose specification (``docker compose
config``, or docker-compose v1's ``config`` where only that is installed), and each
service's command line is accepted by the ``paintlab`` command it runs.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SERVICES = {"postgres", "redis", "migrate", "api", "worker", "scheduler", "rig", "dome-sim"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _compose_command() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def test_the_file_validates_against_the_compose_specification(tmp_path):
    command = _compose_command()
    if command is None:
        pytest.skip("neither `docker compose` nor docker-compose is installed (scripts/setup.sh installs one as root)")
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}  # no .env values: must still be a valid file
    for profile in ([], ["--profile", "sim"]):
        result = subprocess.run([*command, "-f", str(COMPOSE), *profile, "config", "-q"], capture_output=True,
                                text=True, env=env, cwd=tmp_path)
        assert result.returncode == 0, result.stderr


def test_all_the_services_are_there_with_health_checks_and_ordering(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    assert services["dome-sim"]["profiles"] == ["sim"]
    for name in ("postgres", "redis", "api", "rig", "dome-sim"):
        assert "healthcheck" in services[name], name
    assert services["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("api", "worker", "scheduler"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully", name
    assert "ports" not in services["worker"] and "container_name" not in services["worker"]  # --scale works


def test_no_secret_has_a_default(compose):
    text = COMPOSE.read_text()
    for name in ("POSTGRES_PASSWORD", "PAINTLAB_SECRET_KEY"):
        uses = re.findall(r"\$\{" + name + r"(:?-[^}]*)?\}", text)
        assert uses and all(use in ("", ":-") for use in uses), (name, uses)
    assert compose["x-paintlab"]["environment"]["PAINTLAB_ENVIRONMENT"] == "production"


def _paintlab_commands(compose) -> dict[str, list[str]]:
    found = {}
    for name, service in compose["services"].items():
        command = service.get("command")
        if not command:
            continue
        if command[:2] == ["sh", "-c"]:
            command = shlex.split(command[2].replace("$$", "$").removeprefix("exec "))
        if command[0] == "paintlab":
            found[name] = [re.sub(r'^"?\$(\w+)"?$', "1", part) for part in command[1:]]
    return found


def test_every_service_command_is_one_paintlab_accepts(compose):
    commands = _paintlab_commands(compose)
    assert set(commands) == {"migrate", "api", "worker", "scheduler", "rig", "dome-sim"}
    from paintlab.cli import build_parser, load_handler

    parser = build_parser()
    for name, args in commands.items():
        try:  # parsed as `paintlab` parses them: an unknown command, option or value exits 2
            parsed = parser.parse_args(args)
        except SystemExit as error:
            pytest.fail(f"{name}: paintlab {' '.join(args)} is refused (exit {error.code})")
        assert getattr(parsed, "run", None), f"{name}: paintlab {' '.join(args)} names no command"
        assert callable(load_handler(parsed.run)), f"{name}: paintlab {' '.join(args)}'s handler does not load"
