"""The reproduction's tables: the paper's reductions read as the paper does, PM's losses in plain sight."""

from __future__ import annotations

from ctm.common.scenario import load_scenario
from ctm.apps.campaign import RunRecord
from ctm.apps.pool import Run
from results import a_result
from ctm.apps.reproduce import TABLES, family_tables, paper_table


def outcome(method: str, metrics: dict, kind: str = "sinusoids", seed: int = 0) -> RunRecord:
    scenario = load_scenario("paper-2link", [f"control.method={method}", f"disturbance.kind={kind}"])
    run = Run(f"{method}-{kind}-{seed}", {"seed": seed}, (), scenario)
    return RunRecord(run, "done", a_result(method=method, **metrics))


def test_table_one_gives_the_papers_reductions_and_ours_both_ways() -> None:
    table = TABLES[0]
    text, losses = paper_table(table, [outcome("PM", {table.metric: [0.1, 0.4]}),
                                       outcome("OB", {table.metric: [0.2, 0.2]})])
    assert "| PM below OB, paper | +39 % | +58 % |" in text  # 1 − 0.1364/0.2221, 1 − 0.1466/0.3452
    assert "| OB above PM, paper | +63 % | +135 % |" in text
    assert "| PM below OB, ours | +50 % | **-100 %** |" in text  # a loss is bold
    assert "| OB above PM, ours | +100 % | **-50 %** |" in text
    assert [(loss.joint, loss.better) for loss in losses] == [(2, {"OB": 0.2})]


def test_family_table_has_mean_and_spread_over_seeds_and_names_who_beats_pm() -> None:
    runs = [outcome(m, {metric: [v + seed * 0.02, 0.5] for metric in
                        ("rms_velocity_estimation_error", "rms_tracking_error", "steady_state_error")},
                    kind, seed)
            for kind in ("none", "step") for seed in (0, 1)
            for m, v in (("PM", 0.30 if kind == "none" else 0.10), ("OB", 0.20))]
    text, losses = family_tables(runs)
    assert "mean ± std over 2 seeds" in text
    assert "| none | 1 | 0.3100 ± 0.0141 | 0.2100 ± 0.0141 | **-48 %** | **OB** |" in text
    assert "| step | 1 | 0.1100 ± 0.0141 | 0.2100 ± 0.0141 | +48 % | — |" in text
    assert "| none | 2 | 0.5000 ± 0.0000 | 0.5000 ± 0.0000 | +0 % | — |" in text  # a tie is no loss
    assert {(loss.where, loss.joint) for loss in losses} == {("none disturbance", 1)}
