"""The ``microclear`` command as a newcomer meets it (issue 16): every option says what it does and
its default, ``--csv``/``--plot`` say what they wrote, and a bad output path or database URL is one
line and exit 2 — never a traceback."""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.cli.scenarios import build_parser, main
from tests.conftest import EXAMPLES

PAPER = str(EXAMPLES / "paper_finite.json")


def _parsers(
    parser: argparse.ArgumentParser, name: str = "microclear"
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from _parsers(p, f"{name} {sub}")


def test_every_option_of_every_command_has_help_that_shows_its_default() -> None:
    seen, bare = 0, []
    for name, parser in _parsers(build_parser()):
        formatter = parser._get_formatter()
        for action in parser._actions:
            if not action.option_strings or isinstance(action, argparse._HelpAction | argparse._VersionAction):
                continue
            seen += 1
            shown = formatter._expand_help(action) if action.help else ""
            if not action.help or not ("default" in shown or (action.required and "required" in shown)):
                bare.append(f"{name} {action.option_strings[0]}: {shown!r}")
    assert seen >= 35 and bare == []  # every option of every command (38 today)


def test_help_shows_numbers_and_flags_with_their_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["shape", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "bisection steps (default: 30)" in text and "print one JSON object (default: off)" in text
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    assert "(default: 8000)" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("command", ["serve", "worker", "demo"])
def test_the_service_commands_help_names_the_settings_they_read(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``serve --help`` (issue 35) names the environment it reads, each a real setting."""
    from service.config import Settings

    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = capsys.readouterr().out
    named = set(re.findall(r"MICROCLEAR_[A-Z_]+", text))
    assert {"MICROCLEAR_DATABASE_URL", "MICROCLEAR_ADMIN_TOKEN", "MICROCLEAR_CLOCK"} <= named
    fields = {f"MICROCLEAR_{name.upper()}" for name in Settings.model_fields}
    assert named <= fields, named - fields
    assert "docs/service.md" in text


def test_csv_and_plot_say_on_stderr_what_they_wrote_and_stdout_stays_the_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv, svg = tmp_path / "p.csv", tmp_path / "p.svg"
    assert main(["clear", PAPER, "--json", "--csv", str(csv), "--plot", str(svg)]) == 0
    out, err = capsys.readouterr()
    json.loads(out)  # stdout is the JSON, nothing else
    assert err.splitlines() == [
        f"microclear: wrote the prices of 6 intervals to {csv}",
        f"microclear: wrote the price plot (svg) to {svg}",
    ]
    assert csv.stat().st_size > 0 and svg.read_bytes().startswith(b"<?xml")


@pytest.mark.parametrize("command", ["clear", "simulate", "shape"])
@pytest.mark.parametrize("where", ["missing-dir", "a-directory"])
def test_a_bad_output_path_is_one_line_and_exit_2_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, where: str
) -> None:
    target = tmp_path / "no" / "such" / "p.svg" if where == "missing-dir" else tmp_path
    option = "--plot"
    args = [command, PAPER, option, str(target)]
    if command == "simulate":
        args = [command, str(EXAMPLES / "microgrid.json"), "--days", "1", option, str(target)]
    assert main(args) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith(f"microclear: error: {option} {target}: ")
    assert ("does not exist" if where == "missing-dir" else "is a directory") in err


def test_a_csv_into_a_missing_directory_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["clear", PAPER, "--csv", str(tmp_path / "gone" / "p.csv")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "--csv" in err and "does not exist" in err


URLS = {
    "unsupported": ("mysql://user:secret@db.example/x", "not a database this service can use"),
    "unparsable": ("not a url", "not a database this service can use"),
    "unreachable": ("postgresql+psycopg://user:secret@127.0.0.1:1/x", "cannot be used"),
}


@pytest.mark.parametrize("kind", sorted(URLS))
@pytest.mark.parametrize(
    "command", [["db", "upgrade"], ["db", "current"], ["serve", "--port", "0"], ["worker"], ["demo", "--port", "0"]]
)
def test_a_bad_database_url_is_one_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], kind: str, command: list[str]
) -> None:
    url, says = URLS[kind]
    monkeypatch.setenv("MICROCLEAR_DATABASE_URL", url)
    monkeypatch.setenv("MICROCLEAR_ADMIN_TOKEN", "cli-admin-token-0123456789")
    assert main(command) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("microclear: error: ") and says in err
    assert "secret" not in err and "Traceback" not in err


def test_clear_json_speaks_the_api_s_words_for_the_run_its_intervals_and_agents(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One vocabulary: ``microclear clear --json`` and ``GET /clearings/{id}`` of the same market
    name the same things the same way (``inputs``, ``states``, ``trades``, ``resource_use``,
    ``demand_kwh``, ``supply_kwh``; agents a list), and agree on the numbers."""
    from tests.api.support import migrated_template, paper_community, running_app

    scenario = json.loads(Path(PAPER).read_text(encoding="utf-8"))
    path = tmp_path / "dated.json"
    path.write_text(json.dumps({**scenario, "start": "2027-06-01T00:00:00Z"}), encoding="utf-8")
    assert main(["clear", str(path), "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    with running_app(migrated_template(tmp_path)) as client:
        c = paper_community(client, "vocabulary")
        rest = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert rest["status"] == "succeeded"
    # what only a service run has: its identity, times, window, cap, money in a currency, failure
    service_only = {"id", "community_id", "status", "created_at", "started_at", "finished_at", "snapshot_hash"}
    service_only |= {"window", "shaping_cap", "settlement", "failure", "terminal"}
    assert set(cli) == set(rest) - service_only
    assert set(cli["intervals"][0]) == {k for k, v in rest["intervals"][0].items() if v is not None} - {
        "community_balance",  # money: the service's, in the community's currency
        "advisory",  # a lookahead: the service's windows (a scenario is one window, all of it firm)
    }
    service_agent = {"agent_id", "q_norm_submitted", "q_norm_solved", "capped_by_shaping", "x0_source", "x0_from"}
    service_agent |= {"x0_carried_by", "x0_age", "x0_stale", "x0_deviation"}
    assert set(cli["agents"][0]) == set(rest["agents"][0]) - service_agent - {"filled_intervals"}
    assert [a["name"] for a in cli["agents"]] == [a["name"] for a in rest["agents"]] == ["b1", "b2", "b3"]
    for mine, theirs in zip(cli["agents"], rest["agents"], strict=True):
        assert mine["trades"] == pytest.approx(theirs["trades"], rel=1e-6, abs=1e-6)
        assert mine["supply_kwh"] == theirs["supply_kwh"]
    assert [i["supply_kwh"] for i in cli["intervals"]] == [i["supply_kwh"] for i in rest["intervals"]]
    assert cli["prices"] == pytest.approx(rest["prices"], rel=1e-6, abs=1e-6)
    assert cli["intervals"][1]["start"] == "2027-06-01T01:00:00+00:00" == cli["intervals"][0]["end"]


def test_clear_says_when_the_engine_stopped_at_its_rounding_floor(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A researcher's scenario with a building whose H has condition number 8e7: the summary line
    says the Newton engine stopped at its rounding floor (solver.engine.FLOOR_FACTOR), and
    ``--json`` carries ``dual_rounding_floor`` with the residual it reached; the paper's market
    does not say it."""
    from tests.solver.markets import agent_json, ill_conditioned_agent

    market = ill_conditioned_agent(3)
    scenario = {"horizon": market.horizon, "agents": [agent_json(a) for a in market.agents]}
    path = tmp_path / "stiff.json"
    path.write_text(json.dumps(scenario), encoding="utf-8")
    assert main(["clear", str(path)]) == 0
    assert "newton optimal in " in (out := capsys.readouterr().out) and " iterations at its rounding floor, " in out
    assert main(["clear", str(path), "--json"]) == 0
    solver_report = json.loads(capsys.readouterr().out)["solver"]
    assert solver_report["dual_rounding_floor"] is True and solver_report["dual_kkt_residual"] <= 1e-7
    assert main(["clear", PAPER]) == 0
    assert "rounding floor" not in capsys.readouterr().out
