"""The fast engine is continuous where the model is (issue 11 item 5).

A located event must land at its instant whatever the last bits of a parameter, so a
1e-12 relative change of a parameter may change a metric only by round-off amplified
through the run, not by a different step sequence. Checked on the paper's T_C+20 % W/O
case (on the previous, non-robust paper-fit it stuck 6e-6 rad inside its 2 % band edge, a
knife edge for the settling time) and on 20 random +-25 % samples, W/O and W, against each
run's own unperturbed twin.
"""

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import FRICTION_NAMES, PARAMETER_NAMES, load_preset, make_options
from gimbal_mc.engine.reference import reference_run

pytestmark = pytest.mark.slow

REL_CHANGE = 1e-12
MAX_REL_EFFECT = 1e-6
BAND = 0.02  # the 2 % settling band, rad for the 1 rad step


def test_T_C_7_2_and_6_times_1_2_settle_alike_and_as_the_reference():
    """7.2 and 6*1.2 = 7.199999999999999 differ in the last bit. Before the fix the
    locator stopped on a trial point on the unswitched side of a breakaway, the event
    landed on the grid point instead, and the two settled at 37.65 s and 30.02 s."""
    base = load_preset().replace(K_s=0.0)
    values = (7.2, 6.0 * 1.2)
    assert values[0] != values[1]
    fast = engine.simulate({"T_C": list(values)}, preset=base, gain=0.0)
    ts = fast.settling_time_2pct_s.to_numpy()
    assert abs(ts[0] - ts[1]) <= MAX_REL_EFFECT * ts[0]
    assert (fast.event_count.to_numpy() == fast.event_count.iloc[0]).all()
    opts = make_options()
    for tc, t_fast in zip(values, ts):
        p = base.replace(T_C=tc)
        ref = reference_run(p, opts, t_out=np.array([35.0]))
        assert abs(t_fast - ref.metrics["settling_time_2pct_s"]) < 0.05
        # the stuck angle at t = 35 s (on the previous fit, 6e-6 rad inside the band edge)
        beta_ref = ref.states["beta_rad"][0]
        beta_fast = engine.trajectory(p, dt_out_s=5.0, t_end_s=35.0, sensitivity=None).beta_rad.iloc[-1]
        assert abs(beta_fast - beta_ref) < 1e-6
        assert abs(beta_fast - 1.0) < BAND


def _cases(n=20, seed=11, level=0.25):
    base = load_preset()
    rng = np.random.default_rng(seed)
    rows = [{**base.as_dict(), "T_C": base.T_C * 1.2}]  # the paper's T_C+20 % case
    for _ in range(n):
        d = base.as_dict()
        for k in FRICTION_NAMES:
            d[k] *= rng.uniform(1 - level, 1 + level)
        rows.append(d)
    return rows


def _perturbed_table(rows, gain):
    """Each case, then each nonzero parameter of it moved by +-REL_CHANGE relative."""
    table = []
    for case, row in enumerate(rows):
        row = {**row, "K_s": gain}
        table.append({**row, "case": case, "moved": ""})
        for name in PARAMETER_NAMES:
            if row[name] == 0.0:
                continue
            for sign in (1.0, -1.0):
                table.append({**row, name: row[name] * (1.0 + sign * REL_CHANGE), "case": case,
                              "moved": f"{name}{'+' if sign > 0 else '-'}"})
    return pd.DataFrame(table)


@pytest.mark.parametrize("gain", ["W/O", "W"])
def test_a_1e_12_change_of_any_parameter_moves_no_metric_by_more_than_1e_6(gain):
    base = load_preset()
    table = _perturbed_table(_cases(), 0.0 if gain == "W/O" else base.K_s)
    out = engine.simulate(table[list(PARAMETER_NAMES)])
    assert (out.status == "ok").all()
    cases = table.case.to_numpy()
    sequence_changes = 0
    failures = []
    for case in np.unique(cases):
        rows = np.flatnonzero(cases == case)
        twin = out.iloc[rows[0]]
        for i in rows[1:]:
            run = out.iloc[i]
            what = f"case {case}, {table.moved.iloc[i]}"
            if run.event_count != twin.event_count or run.stick_count != twin.stick_count:
                # a true switching-sequence change: the stuck angle must still be continuous
                sequence_changes += 1
                d = abs(run.steady_state_error_rad - twin.steady_state_error_rad)
                if d > MAX_REL_EFFECT * abs(twin.steady_state_error_rad):
                    failures.append(f"{what}: sequence changed and the final angle moved by {d:.3g} rad")
                continue
            for m in engine.METRIC_NAMES:
                a, b = float(twin[m]), float(run[m])
                if abs(a - b) <= MAX_REL_EFFECT * abs(a):
                    continue
                at_band_edge = abs(abs(twin.steady_state_error_rad) - BAND) < 1e-9
                if m == "settling_time_2pct_s" and at_band_edge:
                    continue  # stuck on the band edge itself: settling may jump, the angle may not
                failures.append(f"{what}: {m} {a!r} -> {b!r}")
    assert not failures, "\n".join(failures[:20])
    assert sequence_changes <= 1
