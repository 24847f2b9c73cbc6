"""supervision/fleet.py (the plan, the options): a distributed run's plan hands each role only the secrets
its role needs (least privilege, checked on the plan as data: nothing is started), and the fleet's options are
refused in one line where they are bad."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ConfigError
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import IDENTITY_ENV, QPU, RunAuth
from common.wire.signing import KEY_ENV, PUB_ENV
from supervision.fleet import FleetOptions, plan_run
from supervision.training_run import RunRequest
from supervision.viewer import ViewerOptions


def a_plan(tmp_path: Path, **fleet: object):
    req = RunRequest(tmp_path, "r1", preset="kool-cvrp20", overrides=("train.epochs=1",))
    return plan_run(req, FleetOptions(**{"actors": 3, "port": 7447, **fleet}), ["--rerun", "none"], "r1",
                    tmp_path / "r1")


def test_each_role_gets_only_its_own_secrets(tmp_path: Path) -> None:
    plan = a_plan(tmp_path, gateway=True)
    run_secret = plan.learner.env[SECRET_ENV]
    run = RunAuth.from_text(run_secret, "the run secret")
    public = plan.learner.env[PUB_ENV]
    assert len(run_secret) == 64 and KEY_ENV in plan.learner.env  # the learner alone signs
    assert plan.gateway is not None
    assert plan.gateway.env[SECRET_ENV] == run.service_text(QPU) != run_secret  # checks clients, speaks for none
    assert KEY_ENV not in plan.gateway.env and plan.gateway.env[PUB_ENV] == public
    idents = set()
    for c in plan.actors:
        assert c.env[SECRET_ENV] == "" and KEY_ENV not in c.env and c.env[PUB_ENV] == public
        assert c.env[IDENTITY_ENV] == run.identity_text(c.name)  # its own key, derived from the run secret
        idents.add(c.env[IDENTITY_ENV])
    assert len(idents) == 3  # no actor can speak as another
    for c in [plan.learner, plan.gateway, *plan.actors]:  # never on a command line (ps shows those)
        line = " ".join(c.argv)
        assert run_secret not in line and plan.learner.env[KEY_ENV] not in line
        assert all(c.env.get(IDENTITY_ENV, "-") not in line for c in plan.actors)


def test_two_plans_never_share_a_secret(tmp_path: Path) -> None:
    one, two = a_plan(tmp_path), a_plan(tmp_path)
    assert one.learner.env[SECRET_ENV] != two.learner.env[SECRET_ENV]
    assert one.learner.env[KEY_ENV] != two.learner.env[KEY_ENV]


def test_the_plan_passes_the_run_and_the_roles_options(tmp_path: Path) -> None:
    plan = a_plan(tmp_path, threads=2, actor_args=("--max-batches", "5"), learner_args=("--checkpoint-every", "9"))
    assert plan.endpoint == "tcp/127.0.0.1:7447" and plan.threads == 2 and plan.gateway is None
    learner = plan.learner.argv
    assert learner[learner.index("--preset") + 1] == "kool-cvrp20"
    assert learner[learner.index("--set") + 1] == "train.epochs=1" and learner[-2:] == ["--checkpoint-every", "9"]
    for i, c in enumerate(plan.actors):
        assert c.name == f"a{i}" and c.argv[c.argv.index("--actor-id") + 1] == c.name
        assert c.argv[-2:] == ["--max-batches", "5"] and "--qpu-gateway" not in c.argv
    resumed = plan_run(RunRequest(tmp_path, resume="r1", epochs=4), FleetOptions(1), [], "r1", tmp_path / "r1")
    assert "--preset" not in resumed.learner.argv
    at = resumed.learner.argv.index("--resume")
    assert resumed.learner.argv[at + 1: at + 3] == ["--epochs", "4"]


@pytest.mark.parametrize("fleet, says", [
    (FleetOptions(0), "--actors >= 1"),
    (FleetOptions(1, max_restarts=-1), "--max-restarts must be >= 0"),
    (FleetOptions(1, watchdog_s=0.0), "--watchdog must be > 0"),
    (FleetOptions(1, watchdog_s=float("nan")), "--watchdog must be > 0"),
    (FleetOptions(1, qpu_layout="ring"), "--qpu-layout must be one of"),
    (FleetOptions(1, gateway=True, qpu_shots=0), "--qpu-shots must be >= 1"),
])
def test_bad_fleet_options_are_refused_in_one_line(fleet: FleetOptions, says: str) -> None:
    with pytest.raises(ConfigError) as exc:
        fleet.check()
    assert says in str(exc.value) and "\n" not in str(exc.value)


def test_a_viewer_mode_must_be_one_of_the_five() -> None:
    assert ViewerOptions().mode == "save"
    with pytest.raises(ValueError, match="not one of none, save, connect, spawn, serve"):
        ViewerOptions("web")


def test_the_recordings_size_limit_reaches_every_role_and_a_bad_one_is_refused() -> None:
    from launch.local import build_parser, viewer_options

    opts = viewer_options(build_parser().parse_args(["--rerun-max-mb", "64"]))
    assert opts.max_mb == 64.0
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(ConfigError, match="--rerun-max-mb must be a positive number"):
            viewer_options(build_parser().parse_args(["--rerun-max-mb", bad]))
    for role in ("learner", "actors", "qpu_gateway"):  # each role's parser takes the limit launch.local forwards
        mod = __import__(f"{role}.__main__", fromlist=["build_parser"])
        assert mod.build_parser().parse_args(["--run-id", "r", "--rerun-max-mb", "64"]).rerun_max_mb == 64.0
