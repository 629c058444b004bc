"""No false proof from any input: four routes that once printed "proved" for false claims,
the resume file's checks, and a soundness fuzz whose every "proved" is sampled against the
filter's exact LP."""

import json
import math

import casadi as ca
import numpy as np
import pytest
from conftest import lp_violation, sampled_ok

from safefilter import ControlAffineSystem, StateIndex, UndefinedIndexError
from verify import certify
from verify.__main__ import INTERNAL, PROVED, REFUTED, UNKNOWN, USAGE, main
from verify.resume import ResumeError


def folded(bound: float, coeff: float = 0.3, gain: float = -6.7, u_max: float = 1e5):
    """x_dot = gain u, |u| <= u_max, one constant row coeff u <= bound: CasADi folds
    gain * (bound / coeff) into one double when the margin is built."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(
        x, u, x_dot=gain * u, u_min=[-u_max], u_max=[u_max],
        input_constraints=[(ca.SX(-np.inf), ca.SX(coeff), ca.SX(bound))],
    )  # fmt: skip
    return StateIndex(system, [x[0]])


def test_route_3_a_folded_constant_row_is_not_proved():
    x_top = 116133.33333333334  # the exact margin there is +2.3e-12, the LP's t* 1.5e-11
    cert = certify(folded(5200.0), ([x_top - 1e-3], [x_top]), None, eta=1.0)
    assert cert.status != "proved"
    assert lp_violation(folded(5200.0), 1.0, np.array([x_top])) > 0


@pytest.mark.parametrize("bound", [0.52, 52.0, 5200.0, 5.2e5, 5.2e7, 5.2e9])
def test_folded_rows_at_every_magnitude_prove_only_what_holds(bound):
    u_top = min(1e5 * 1e4, bound / 0.3)  # u_max large enough that the row binds
    index = folded(bound, u_max=1e9)
    edge = 6.7 * u_top  # margin x - 6.7 u_top: zero at the edge
    for top, truth in ((edge * (1 - 1e-9), True), (np.nextafter(edge, np.inf) * (1 + 1e-15), None)):
        cert = certify(index, ([top * 0.999], [top]), None, eta=1.0, max_boxes=20_000)
        if cert.status == "proved":
            assert sampled_ok(index, 1.0, ([top * 0.999], [top]))
        if truth:
            assert cert.status == "proved"


def test_route_2_infinite_or_nan_bounds_are_refused():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)  # 1-D double integrator, phi = v
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(x[1], u), u_min=-1, u_max=1)
    index = StateIndex(system, [x[1]])
    for lo, hi in (([0, -np.inf], [0, np.inf]), ([0, np.nan], [0, 1]), ([0, 0], [0, np.inf])):
        with pytest.raises(ValueError, match="must be finite"):
            certify(index, (lo, hi), None, eta=0.5)
    assert certify(index, ([0, -10], [0, 10]), None, eta=0.5).status == "refuted"


def test_route_4_the_filters_nan_semantics_are_the_claims():
    """phi = fmin(sqrt(x1), 1) + 1e-3 x0 - 0.5 on x1 < 0: the filter evaluates
    fmin(NaN, 1) = 1, so phi = 0.5005 there and no control helps (t* = 0.4995)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(u, 0), u_min=-1, u_max=1)
    index = StateIndex(system, [ca.fmin(ca.sqrt(x[1]), 1) + 1e-3 * x[0] - 0.5])
    box = ([-1, -1], [1, -0.5])
    for compiled in (True, False):
        assert certify(index, box, None, eta=1.0, compiled=compiled).status == "refuted"
    truly_undefined = StateIndex(system, [ca.sqrt(x[1]) + 1e-3 * x[0] - 0.5])
    with pytest.raises(UndefinedIndexError, match="not finite"):
        certify(truly_undefined, box, None, eta=1.0)


def test_route_1_resume_needs_an_unknown_result_of_this_claim(tmp_path):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)  # a claim that takes a few hundred boxes
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(x[1], u), u_min=-1, u_max=1)
    index = StateIndex(system, [x[0] ** 2 + x[1] - 1.0])
    region = ([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ResumeError):
        certify(index, region, None, eta=1.0, resume_from=[])
    partial = certify(index, region, None, eta=1.0, max_boxes=8, batch=4)
    assert partial.status == "unknown" and partial.token
    whole = certify(index, region, None, eta=1.0)
    again = certify(index, region, None, eta=1.0, resume_from=partial)
    assert again.status == whole.status
    from dataclasses import replace

    forged = [
        replace(partial, undecided=partial.undecided[:1]),  # fewer boxes: a smaller claim
        replace(partial, proved_fraction=0.999),  # a larger decided share
        replace(partial, status="proved"),  # a finished result
        replace(partial, token="0" * 64),  # a hand-written file
        replace(partial, undecided=[(np.array([-5.0, 0.0]), np.array([1.0, 1.0]))]),  # outside
        replace(partial, undecided=[(np.array([0.0]), np.array([1.0]))]),  # shape
    ]
    for bad in forged:
        with pytest.raises(ResumeError):
            certify(index, region, None, eta=1.0, resume_from=bad)
    with pytest.raises(ResumeError, match="another claim"):
        certify(index, region, None, eta=0.5, resume_from=partial)  # another eta
    other = StateIndex(system, [x[0] ** 2 + x[1] - 0.9])
    with pytest.raises(ResumeError, match="another claim"):
        certify(other, region, None, eta=1.0, resume_from=partial)


def test_cli_resume_refuses_what_it_cannot_trust(tmp_path, capsys):
    args = ["certify", "--v-max", "0", "--max-boxes", "3000", "--json"]
    assert main(args) == UNKNOWN
    saved = json.loads(capsys.readouterr().out)
    assert saved["token"] and saved["claim_digest"]
    cases = {
        "edited": dict(saved, undecided=saved["undecided"][:1]),
        "refuted": dict(saved, verdict="refuted"),
        "handwritten": {**saved, "token": "", "undecided": [saved["undecided"][0]]},
    }
    for name, content in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(content))
        with pytest.raises(SystemExit) as exc:
            main(["certify", "--v-max", "0", "--resume", str(path)])
        assert exc.value.code == USAGE, name
        assert "--resume" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(json.dumps(saved))
    with pytest.raises(SystemExit) as exc:  # the same file for another claim (k = 2)
        main(["certify", "--v-max", "0", "--k", "2", "--resume", str(other)])
    assert exc.value.code == USAGE and "another claim" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args",
    [
        ["synthesize", "--rounds", "-1"],
        ["synthesize", "--k-values", "-1"],
        ["synthesize", "--margins", "nan"],
        ["synthesize", "--k-values", "inf"],
    ],
)
def test_bad_synthesis_values_are_usage_errors_not_refutations(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == USAGE


def test_an_internal_error_is_never_refuted(monkeypatch, capsys):
    import verify.__main__ as cli

    def boom(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "certify", boom)
    assert main(["certify", "--max-boxes", "10"]) == INTERNAL != REFUTED
    assert "internal error" in capsys.readouterr().err


def test_json_is_json_when_no_control_exists(capsys):
    # speeds beyond the bound: at v = 0.03, |v + u| <= 0.02 holds for no |u| <= 0.005
    args = ["certify", "--u-max", "0.005", "--robot-speed", "0.03", "--json"]
    code = main(args)
    text = capsys.readouterr().out
    out = json.loads(text)  # strict: no Infinity
    assert "Infinity" not in text and code == REFUTED
    if out["counterexample"]["margin"] is None:
        assert out["counterexample"]["empty_control_set"]


def test_batch_and_budget_are_checked():
    index = folded(5200.0)
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="batch"):
            certify(index, ([0.0], [1.0]), None, eta=1.0, batch=bad)


def test_an_infinite_constant_compiles():
    from verify.interval_c import CompiledIntervalFunction

    x = ca.SX.sym("x", 1)
    fn = ca.Function("f", [x], [ca.fmin(x[0], ca.inf) + ca.fmax(x[0], -ca.inf)])
    lo, hi = CompiledIntervalFunction(fn)(np.array([[0.0]]), np.array([[1.0]]))
    assert lo[0, 0] <= 0.0 and hi[0, 0] >= 2.0


@pytest.mark.parametrize("compiled", [False, True])
def test_sin_and_cos_keep_their_peaks_at_large_arguments(compiled):
    from verify.interval import IntervalFunction
    from verify.interval_c import CompiledIntervalFunction

    x = ca.SX.sym("x", 1)
    fn = ca.Function("f", [x], [ca.vertcat(ca.sin(x[0]), ca.cos(x[0]))])
    ifn = CompiledIntervalFunction(fn) if compiled else IntervalFunction(fn)
    for centre in (6e9, 1e12, 3.3e15):
        k = np.round((centre - np.pi / 2) / (2 * np.pi))
        peak = float(np.pi / 2 + 2 * np.pi * k)  # sin's maximum near the centre
        lo, hi = ifn(np.array([[peak - 1e-3]]), np.array([[peak + 1e-3]]))
        assert hi[0, 0] >= math.sin(peak) and hi[0, 0] >= 1.0 - 1e-6


def test_soundness_fuzz_every_proof_holds_at_sampled_states():
    """Random folded rows, regions (zero-width sides included) and indices undefined on
    part of the region: every "proved" is sampled with the filter's LP."""
    rng = np.random.default_rng(7)
    proofs = 0
    for trial in range(40):
        bound = float(10 ** rng.uniform(-1, 8)) * float(rng.choice([1.0, 3.0, 7.7]))
        coeff = float(rng.choice([0.3, 0.7, 1.1, 3.0]))
        gain = float(rng.choice([-6.7, -0.3, 2.9]))
        index = folded(bound, coeff=coeff, gain=gain, u_max=1e10)
        edge = abs(gain) * bound / coeff
        top = edge * (1 + float(rng.choice([-1e-6, -1e-12, 0.0, 1e-15, 1e-9])))
        width = float(rng.choice([0.0, 1e-3, 1.0])) * max(1.0, abs(top)) * 1e-6
        box = ([top - width], [top])
        cert = certify(index, box, None, eta=1.0, max_boxes=5_000)
        if cert.status == "proved":
            proofs += 1
            assert sampled_ok(index, 1.0, box, n=50, seed=trial), (bound, coeff, gain, top)
    assert proofs > 5


def test_fuzz_regions_with_infinite_nan_or_zero_width_bounds():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(x[1], u), u_min=-1, u_max=1)
    index = StateIndex(system, [x[1] + 0.1 * x[0] ** 2])
    rng = np.random.default_rng(3)
    specials = [np.inf, -np.inf, np.nan]
    for _ in range(30):
        lo = rng.uniform(-2, 0, 2)
        hi = lo + rng.choice([0.0, 0.5, 2.0], 2)  # zero-width sides included
        bad = rng.random() < 0.5
        if bad:
            (lo if rng.random() < 0.5 else hi)[rng.integers(2)] = rng.choice(specials)
        if bad:  # refused: not finite (or, for a bound of inf below, lo > hi)
            with pytest.raises(ValueError, match="finite|lo <= hi"):
                certify(index, (lo, hi), None, eta=1.0, max_boxes=2_000)
            continue
        cert = certify(index, (lo, hi), None, eta=1.0, max_boxes=2_000)
        if cert.status == "proved":
            assert sampled_ok(index, 1.0, (lo, hi), n=40)


def test_fuzz_mutated_resume_files_are_refused(tmp_path, capsys):
    args = ["certify", "--v-max", "0", "--max-boxes", "2000", "--json"]
    assert main(args) == UNKNOWN
    saved = json.loads(capsys.readouterr().out)
    rng = np.random.default_rng(5)
    for trial in range(12):
        content = json.loads(json.dumps(saved))
        kind = trial % 4
        if kind == 0:  # nudge one bound of one box
            box = content["undecided"][int(rng.integers(len(content["undecided"])))]
            side = box[int(rng.integers(2))]
            side[int(rng.integers(len(side)))] += float(rng.choice([-1e-9, 1e-9]))
        elif kind == 1:
            content["decided_fraction"] = min(1.0, content["decided_fraction"] + 1e-6)
        elif kind == 2:
            del content["undecided"][int(rng.integers(len(content["undecided"])))]
        else:
            content["claim_digest"] = content["claim_digest"][::-1]
        path = tmp_path / f"m{trial}.json"
        path.write_text(json.dumps(content))
        with pytest.raises(SystemExit) as exc:
            main(["certify", "--v-max", "0", "--max-boxes", "10", "--resume", str(path)])
        assert exc.value.code == USAGE, (trial, kind)
        capsys.readouterr()
    intact = tmp_path / "intact.json"
    intact.write_text(json.dumps(saved))
    resumed = main(["certify", "--v-max", "0", "--max-boxes", "10", "--resume", str(intact)])
    assert resumed in (UNKNOWN, PROVED)  # the claim is true: never refuted
