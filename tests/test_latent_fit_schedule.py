"""The fit loop runs to convergence: early stopping on the held-out objective keeps the best
evaluated weights, the plateau schedule lowers the learning rate, an interrupted fit resumes
where it stopped (same curve as an uninterrupted one), and a warm start begins from the given
model (on the synthetic system of `dishctl.latent.synthetic`)."""

from __future__ import annotations

import math

import pytest
import torch

from dishctl.errors import DataError
from dishctl.latent.config import APIAEConfig, FitLatentConfig
from dishctl.latent.metrics import held_objective
from dishctl.latent.synthetic import SyntheticSystem, make_windowsets
from dishctl.latent.train import fit

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data():
    return make_windowsets(SyntheticSystem(n_x=8, seed=1), n_seq=24, T=30, K=6, hop=3, seed=1)


def _cfg(model="dish", **kw):
    base = dict(model=model, apiae=APIAEConfig(K=6, L=8, R=2), epochs=6, batch_size=16, eval_every=1,
                eval_windows=64, lr=1e-2, num_threads=1, seed=0)
    base.update(kw)
    return FitLatentConfig(**base)


def test_early_stopping_keeps_the_best_evaluated_weights_and_lowers_the_lr(data):
    train, held = data
    # lr far too high: the held-out objective soon stops improving
    res = fit(train, held, _cfg("shs", epochs=200, lr=0.3, early_stop_patience=4, lr_patience=1, lr_factor=0.5))
    assert res.stopped == "early_stop" and res.metrics["epochs"] < 200
    evals = [r for r in res.curve if "held_loss" in r]
    best = min(evals, key=lambda r: r["held_loss"])
    assert res.metrics["best_epoch"] == best["epoch"]
    assert res.metrics["epochs"] - res.metrics["best_epoch"] >= 4  # patience counted in evaluations
    # the returned model is the best one, not the last
    assert res.metrics["held_loss"] == pytest.approx(best["held_loss"], rel=1e-6)
    lrs = [r["lr"] for r in res.curve]
    assert lrs[0] == 0.3 and min(lrs) < 0.3 and all(b <= a for a, b in zip(lrs, lrs[1:]))


def test_cosine_schedule_decays_to_the_floor(data):
    train, held = data
    res = fit(train, held, _cfg("shs", epochs=5, lr_schedule="cosine", lr_min=1e-4, early_stop_patience=None))
    lrs = [r["lr"] for r in res.curve]
    assert lrs[0] == pytest.approx(1e-2) and all(b < a for a, b in zip(lrs, lrs[1:]))
    assert lrs[-1] == pytest.approx(1e-4 + 0.5 * (1e-2 - 1e-4) * (1 + math.cos(math.pi * 4 / 5)))


def test_an_interrupted_fit_resumes_to_the_same_curve(data, tmp_path):
    train, held = data
    full = fit(train, held, _cfg(epochs=4), checkpoint=tmp_path / "a.pt")
    fit(train, held, _cfg(epochs=2, checkpoint_every=1), checkpoint=tmp_path / "b.pt")  # "interrupted" after 2
    resumed = fit(train, held, _cfg(epochs=4), checkpoint=tmp_path / "b.pt")
    assert [r["epoch"] for r in resumed.curve] == [1, 2, 3, 4]
    for a, b in zip(full.curve, resumed.curve):
        for k in ("train_elbo", "held_elbo", "lr"):
            if k in a:
                assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-4), (a["epoch"], k)
    assert resumed.metrics["held_elbo"] == pytest.approx(full.metrics["held_elbo"], rel=1e-5)


def test_warm_start_begins_from_the_given_model(data):
    train, held = data
    first = fit(train, held, _cfg(epochs=6))
    warm = fit(train, held, _cfg(epochs=1, seed=5), model=first.model)
    cold = fit(train, held, _cfg(epochs=1, seed=5))
    assert held_objective("dish", warm.curve[0]) < held_objective("dish", cold.curve[0]) - 10.0
    with pytest.raises(DataError, match="warm start from a 'dish' model"):
        fit(train, held, _cfg("shs", epochs=1), model=first.model)


def test_a_warm_start_keeps_the_weights_but_fits_under_this_configs_objective(data):
    """`fit-latent --init`: refitting a model with another noise scale starts from its weights but
    the fitted model (and its objective) is the new config's."""
    train, held = data
    first = fit(train, held, _cfg(epochs=2))
    assert first.model.noise_dt == pytest.approx(0.1)
    cfg = _cfg(epochs=1, apiae=APIAEConfig(K=6, L=8, R=2, noise_dt=1.0))
    warm = fit(train, held, cfg.model_copy(update={"lr": 1e-12}), model=first.model)
    assert warm.model.noise_dt == 1.0 and warm.model.cfg.noise_dt == 1.0
    for (k, a), b in zip(first.model.state_dict().items(), warm.model.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), k  # lr ~ 0: the weights are the given model's
    with pytest.raises(DataError, match="architecture differs"):
        fit(train, held, _cfg(epochs=1, apiae=APIAEConfig(K=6, L=8, R=2, gen_hidden=64)), model=first.model)


def test_selection_on_the_open_loop_root_error_keeps_the_weights_that_predict_best(data):
    """`select_on: root_err_5s`: the open-loop root error is in the curve at every N-th evaluation,
    the kept weights are those of the evaluation where it was lowest (not those of the best ELBO),
    and early stopping counts only those evaluations; the lr schedule still follows the ELBO."""
    from dishctl.latent.metrics import open_loop_row
    from dishctl.latent.synthetic import episode_sequences

    train, held = data
    eps = episode_sequences(SyntheticSystem(n_x=8, seed=1), n=3, T=70)
    cfg = _cfg(epochs=8, open_loop_every=2, select_on="root_err_5s", early_stop_patience=None,
               quality_particles=8)
    res = fit(train, held, cfg, episodes=eps)
    with_ol = [r for r in res.curve if "held_root_err_5s" in r]
    assert [r["epoch"] for r in with_ol] == [1, 3, 5, 7]  # every 2nd evaluation (eval_every 1)
    best = min(with_ol, key=lambda r: r["held_root_err_5s"])
    assert res.metrics["best_epoch"] == best["epoch"]
    # the returned model is that evaluation's: its open-loop error is recomputed exactly
    assert open_loop_row(res.model, eps, cfg)["held_root_err_5s"] == pytest.approx(best["held_root_err_5s"], rel=1e-6)
    with pytest.raises(DataError, match="needs held-out episodes"):
        fit(train, held, cfg)
    with pytest.raises(DataError, match="long enough"):
        fit(train, held, cfg, episodes=episode_sequences(SyntheticSystem(n_x=8, seed=1), n=2, T=40))
    with pytest.raises(ValueError, match="needs open_loop_every"):
        _cfg(select_on="root_err_5s")


def test_early_stopping_on_the_objective_runs_while_the_elbo_rises_and_keeps_the_selected_weights(data):
    """`early_stop_on: objective`: the fit stops only after `patience` evaluations without a better
    held-out ELBO, whatever the selection metric did; the kept weights are still the selection's."""
    from dishctl.latent.synthetic import episode_sequences

    train, held = data
    eps = episode_sequences(SyntheticSystem(n_x=8, seed=1), n=3, T=70)
    common = dict(epochs=40, open_loop_every=1, select_on="root_err_5s", early_stop_patience=2, quality_particles=8)
    by_sel = fit(train, held, _cfg(**common), episodes=eps)
    by_obj = fit(train, held, _cfg(early_stop_on="objective", **common), episodes=eps)
    for res in (by_sel, by_obj):
        evals = [r for r in res.curve if "held_root_err_5s" in r]
        assert res.metrics["best_epoch"] == min(evals, key=lambda r: r["held_root_err_5s"])["epoch"]
    # the objective's own rule: stopped 2 evaluations after its best ELBO (or ran out of epochs)
    elbos = [r["held_elbo"] for r in by_obj.curve]
    best_at = max(range(len(elbos)), key=lambda i: elbos[i])
    assert by_obj.stopped == "epochs" or len(elbos) - 1 - best_at >= 2
    if by_sel.stopped == "early_stop":  # the selection metric's rule counts its own evaluations
        sel = [r["held_root_err_5s"] for r in by_sel.curve]
        assert len(sel) - 1 - min(range(len(sel)), key=lambda i: sel[i]) >= 2
    assert by_obj.metrics["epochs"] != by_sel.metrics["epochs"] or by_obj.stopped != by_sel.stopped
    with pytest.raises(ValueError):
        _cfg(early_stop_on="elbo")


def test_an_absolute_tolerance_keeps_a_fit_far_from_convergence_going():
    """early_stop_min_delta_abs: with |objective| in the hundreds a 3% rule asks for ~15 nats an
    evaluation; a steady 5-nat gain counts under a 3-nat absolute tolerance (the smaller one applies),
    and near zero the relative rule is the stricter and still applies."""
    from dishctl.latent.train import _improves

    assert not _improves(445.0, 450.0, 0.03)  # 5 nats < 3% of 450
    assert _improves(445.0, 450.0, 0.03, 3.0)
    assert not _improves(448.0, 450.0, 0.03, 3.0)  # 2 nats: neither
    assert not _improves(-101.0, -100.0, 0.03, 3.0) and _improves(-104.0, -100.0, 0.03, 3.0)  # 3% of 100 = 3
    assert not _improves(float("nan"), 450.0, 0.03, 3.0)


def test_a_fit_at_fewer_passes_also_reports_its_held_out_elbo_at_the_papers_r(data):
    train, held = data
    one = fit(train, held, _cfg(apiae=APIAEConfig(K=6, L=8, R=1), epochs=2, early_stop_patience=None))
    m = one.metrics
    # R = 1: the ELBO is the first pass's; at R = 4 the three adaptations can only tighten the bound
    assert m["held_elbo"] == pytest.approx(m["held_elbo_first_pass"])
    assert math.isfinite(m["held_elbo_r4"]) and m["held_elbo_r4"] > m["held_elbo"]
    four = fit(train, held, _cfg(apiae=APIAEConfig(K=6, L=8, R=4), epochs=2, early_stop_patience=None))
    assert "held_elbo_r4" not in four.metrics  # its own held_elbo is at R = 4


def test_the_card_and_the_report_read_the_r4_elbo_under_its_own_heading():
    from types import SimpleNamespace

    from dishctl.report.training import elbo_r4
    from stages.fit_latent import _at_r4, _first_pass

    def art(R, **m):
        return SimpleNamespace(metrics={"held_elbo": -20.0, **m},
                               manifest={"config": {"fit_latent": {"apiae": {"R": R}}}})

    assert elbo_r4(art(4)) == -20.0  # an R = 4 fit's own held-out ELBO
    assert elbo_r4(art(1)) is None  # an R = 1 fit's bound is not shown as the R = 4 one
    assert elbo_r4(art(1, held_elbo_r4=-9.0)) == -9.0
    assert _at_r4({"held_elbo_r4": -9.0}) == "; -9.00 at R = 4, the adaptations run at evaluation"
    assert _at_r4({"held_elbo": -20.0}) == ""
    # the first pass's bound is named beside an R = 4 fit's, and not repeated for an R = 1 fit's own
    assert _first_pass({"held_elbo_first_pass": -30.0}, 4) == " (-30.00 at R = 1)"
    assert _first_pass({"held_elbo_first_pass": -20.0}, 1) == ""
