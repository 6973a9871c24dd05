"""experiments.world_targets: the target margins and the budget a target would need."""

import math

import pytest

from experiments import world_targets as wt


def test_fit_per_doubling_recovers_a_line_in_log2_flops():
  xs = [1e13, 2e13, 4e13, 8e13]
  a, b = wt.fit_per_doubling(xs, [1.0 + 0.25 * math.log2(x) for x in xs])
  assert b == pytest.approx(0.25)
  assert a == pytest.approx(1.0)
  with pytest.raises(ValueError, match="two distinct budgets"):
    wt.fit_per_doubling([1e13, 1e13], [0.0, 1.0])


def test_budget_to_reach_zero_extrapolates_the_local_slope():
  # margin -2 at 1e14, +0.5 per doubling: zero after 4 doublings
  xs = [2.5e13, 5e13, 1e14]
  ms = [-3.0, -2.5, -2.0]
  assert wt.budget_to_reach_zero(xs, ms) == pytest.approx(1.6e15, rel=1e-9)
  assert wt.budget_to_reach_zero(xs, [-1.0, -1.5, -2.0]) is None  # worse with compute
  assert wt.budget_to_reach_zero(xs, [-1.0, -0.5, 0.1]) == 1e14  # met at the largest
  assert wt.budget_to_reach_zero([1e14], [-1.0]) is None  # one budget: no slope
  assert wt.budget_to_reach_zero([1e14, 1e14], [-2.0, -1.0]) is None  # nor two runs at one budget
  assert wt.budget_to_reach_zero(xs[::-1], ms[::-1]) == pytest.approx(1.6e15, rel=1e-9)  # any order


def _agg(**cases):
  return {"by_group": {c: dict(v) for c, v in cases.items()}}


def _case(psnr, lpips, cov, dis):
  return dict(psnr=psnr, lpips=lpips, covisible_psnr=cov, disoccluded_psnr=dis)


def _refs():
  copy = _agg(**{c: _case(17.0, 0.15, 17.5, 14.0) for c in wt.CASES})
  warp = _agg(**{c: _case(25.0, 0.05, 30.0, 18.0) for c in wt.CASES})
  ceiling = _agg(**{c: _case(21.0, 0.25, 21.2, 19.0) for c in wt.CASES})
  return copy, warp, ceiling


def _diag(model_nll, copy_nll):
  return {"tables": {f"case:{c}": {"rgb": {"all": dict(model_nll=model_nll, copy_nll=copy_nll)}} for c in wt.CASES}}


def test_margins_sign_says_whether_each_target_is_met():
  copy, warp, ceiling = _refs()
  p3sim = _agg(**{c: _case(18.0, 0.30, 18.7, 16.0) for c in wt.CASES})
  m = wt.margins(p3sim, copy, warp, ceiling, _diag(3.0, 4.5), "nvs")
  assert m["psnr"] == pytest.approx(1.0)  # 18 > 17: met
  assert m["lpips"] == pytest.approx(-0.15)  # 0.30 vs 0.15: not met
  assert m["covisible_psnr"] == pytest.approx(18.7 - (21.2 - 2.0))  # -0.5: not met
  assert m["disoccluded"] == pytest.approx(-2.0)
  assert m["rgb_nll"] == pytest.approx(1.5)
  assert wt.margins(p3sim, copy, warp, ceiling, None, "nvs")["rgb_nll"] is None
  with pytest.raises(ValueError, match="no case 'joint'"):
    wt.margins(_agg(nvs=_case(1, 1, 1, 1)), copy, warp, ceiling, None, "joint")


def test_report_needs_no_budget_for_a_target_the_codec_ceiling_fails():
  copy, warp, ceiling = _refs()
  runs = [
    dict(flops=1e14, eval=_agg(**{c: _case(17.5, 0.40, 18.0, 15.0) for c in wt.CASES}), diagnose=_diag(3.5, 4.5)),
    dict(flops=2e14, eval=_agg(**{c: _case(18.0, 0.35, 18.7, 16.0) for c in wt.CASES}), diagnose=_diag(3.0, 4.5)),
  ]
  rep = wt.report(runs, copy, warp, ceiling)
  nvs = rep["nvs"]
  assert nvs["psnr"]["met"] and nvs["rgb_nll"]["met"]
  # LPIPS improves with compute, but the codec's own LPIPS (0.25) is above copy's (0.15)
  assert nvs["lpips"]["bounded_by_codec"] and nvs["lpips"]["budget_needed"] is None
  # covisible: -1.2 -> -0.5 dB, +0.7 per doubling: crosses zero ~0.71 doublings past 2e14
  assert nvs["covisible_psnr"]["slope_per_doubling"] == pytest.approx(0.7)
  assert nvs["covisible_psnr"]["budget_needed"] == pytest.approx(2e14 * 2 ** (0.5 / 0.7), rel=1e-6)
  md = wt.markdown(rep)
  assert "not through this codec" in md and "doublings" in md
  one = wt.markdown(wt.report(runs[1:], copy, warp, ceiling))
  assert "one budget: no slope to extrapolate" in one and "no gain with compute" not in one


def test_run_flops_is_flops_per_step_times_the_latest_checkpoint(tmp_path):
  import json

  from experiments.configs import tiny
  from p3sim_jax.model import PsiConfig
  from p3sim_jax.train import flops

  c = tiny.get_config()
  (tmp_path / "config.json").write_text(json.dumps({"model": {}, "full": c.to_dict()}))
  for d in ("100", "300", "300.orbax-checkpoint-tmp-1"):
    (tmp_path / "checkpoints" / d).mkdir(parents=True)
  per_step = flops.flops_per_step(PsiConfig.from_config(c.model), c.data.global_batch, c.sequence.length)
  assert wt.run_flops(str(tmp_path)) == pytest.approx(300 * per_step)
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "config.json").write_text(json.dumps({"full": c.to_dict()}))
    wt.run_flops(str(tmp_path / "empty"))
