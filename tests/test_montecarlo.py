import math

import numpy as np
import pytest

from hierlin.errors import InvalidInputError

from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo
from tolerances import FEW_OPS, run_roundoff

SPEC = MonteCarloSpec(controller="sampled-data", t_end=2.0, rate=100.0, settle=1.0,
                      noise_position=0.002, force=0.005)


def test_seeding_does_not_depend_on_the_split():
    serial = monte_carlo(SPEC, 4, seed=11, executor="serial")
    local = monte_carlo(SPEC, 4, seed=11, executor="local", workers=2)
    assert serial == local
    # a sample's draws do not depend on how many samples there are
    assert monte_carlo(SPEC, 2, seed=11, executor="serial") == serial[:2]
    assert monte_carlo(SPEC, 2, seed=12, executor="serial") != serial[:2]
    assert all(r["status"] == "completed" for r in serial)


def test_dask_local_cluster_equals_local():
    import distributed  # the dask extra: installed in CI
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        dask_rows = monte_carlo(SPEC, 10, seed=11, executor="dask", scheduler=client)  # chunks of 2 samples
    assert dask_rows == monte_carlo(SPEC, 10, seed=11, executor="serial")  # one chunk of 10


def test_cli_montecarlo(tmp_path, capsys):
    from hierlin.cli import main

    assert main(["montecarlo", "--n", "2", "--t-end", "1.0", "--rate", "100", "--executor", "serial",
                 "--out", str(tmp_path)]) == 0
    assert "2/2 completed" in capsys.readouterr().out
    assert len((tmp_path / "montecarlo.csv").read_text().splitlines()) == 3


QUICK = MonteCarloSpec(controller="sampled-data", t_end=0.3, rate=100.0, settle=0.1)


def test_stream_resume_and_foreign_streams(tmp_path):
    """Every finished sample is in the stream as it finishes; a resumed run reads them back
    (a last line cut by a kill is dropped) and returns the rows of an uninterrupted run."""
    import json

    from hierlin.errors import InvalidInputError

    stream = tmp_path / "s.jsonl"
    full = monte_carlo(QUICK, 3, seed=5, executor="serial", stream=stream)
    lines = stream.read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[0])["n"] == 3
    assert [json.loads(line) for line in lines[1:]] == full
    stream.write_text("\n".join(lines[:2]) + "\n" + lines[2][:17])  # killed while writing sample 1
    calls = []
    import hierlin.studies.montecarlo as mc

    real = mc.run_samples
    mc.run_samples = lambda *a: calls.extend(a[1]) or real(*a)
    try:
        again = monte_carlo(QUICK, 3, seed=5, executor="serial", stream=stream, resume=True)
    finally:
        mc.run_samples = real
    assert again == full and calls == [1, 2]  # sample 0 was read back, not run again
    assert stream.read_text().splitlines()[1:] == lines[1:]  # the cut line was cut off first
    with pytest.raises(InvalidInputError, match="started with seed = 5"):
        monte_carlo(QUICK, 3, seed=6, executor="serial", stream=stream, resume=True)
    with pytest.raises(InvalidInputError, match="started with spec"):
        monte_carlo(MonteCarloSpec(t_end=0.2, settle=0.1), 3, seed=5, executor="serial", stream=stream, resume=True)
    stream.write_text(lines[0] + "\n" + '{"i": 7}\n')
    with pytest.raises(InvalidInputError, match="line 2 is not a sample of this run"):
        monte_carlo(QUICK, 3, seed=5, executor="serial", stream=stream, resume=True)


def test_bad_seed_and_counts():
    from hierlin.errors import InvalidInputError

    for kw, match in (({"seed": -1}, "seed must be a nonnegative integer"), ({"seed": 1.5}, "seed"),
                      ({"retries": -1}, "retries"), ({"executor": "gpu"}, "executor"),
                      ({"workers": 0}, "workers")):
        with pytest.raises(InvalidInputError, match=match):
            monte_carlo(QUICK, 2, **kw)


def _dies_on_sample_1(spec_d, indices, entropy, nthreads=None):
    """A worker that dies (as if killed) whenever its chunk holds sample 1."""
    import os

    from hierlin.studies.montecarlo import _REAL_RUN_SAMPLES

    if 1 in indices:
        os._exit(9)
    return _REAL_RUN_SAMPLES(spec_d, indices, entropy, nthreads)


def test_a_sample_that_always_kills_its_worker_is_given_up_after_the_retries(tmp_path, monkeypatch):
    """The other samples finish and stay in the stream; the error names the sample."""
    import json

    import hierlin.studies.montecarlo as mc
    from hierlin.errors import HierlinError

    monkeypatch.setattr(mc, "_REAL_RUN_SAMPLES", mc.run_samples, raising=False)
    monkeypatch.setattr(mc, "run_samples", _dies_on_sample_1)
    stream = tmp_path / "s.jsonl"
    with pytest.raises(HierlinError, match=r"samples \[1\] lost their worker process 2 times when run alone"):
        monte_carlo(QUICK, 4, seed=3, executor="local", workers=2, retries=1, stream=stream)
    kept = sorted(json.loads(line)["i"] for line in stream.read_text().splitlines()[1:])
    assert kept == [0, 2, 3]  # its neighbours in the pool were run again, not given up


def test_a_row_does_not_depend_on_its_batch_nor_on_the_loop():
    """The samples flown in one batch, in batches of other sizes, one at a time, and one at a
    time through simulate() on the Python RK4 loop: the same rows (the batch bit for bit; the
    Python loop to rounding: tolerances.run_roundoff of the run in the load's 3 coordinates)."""
    import dataclasses

    import hierlin.studies.montecarlo as mc
    from hierlin.sim.api import simulate

    spec = dataclasses.replace(SPEC, t_end=1.0, settle=0.5, m_L=0.2)
    d = dataclasses.asdict(spec)
    whole = mc.run_samples(d, [0, 1, 2, 3, 4], 9)
    assert mc.run_samples(d, [3, 1], 9) == [whole[3], whole[1]]
    assert [mc.run_sample(d, k, 9) for k in range(5)] == whole
    for k in (0, 3):
        s, params, x0, cond = mc._setup(spec, k, 9)
        ctrl = mc.make_controller(spec.controller, mc.QuadLoad(), mc.Saddle(spec.period), rate=spec.rate)
        res = simulate(mc.QuadLoad(params), ctrl, x0, spec.t_end, sampling=cond, integrator="python")
        row = mc._row(spec, k, s, mc.Saddle(spec.period), res.status, res.t_final, res.t, res.x)
        assert row["status"] == whole[k]["status"] == "completed"
        # the two loops' states differ by rounding only (run_roundoff), the error is a norm of 3 of them,
        # and the norm, the mean and the root round at FEW_OPS of the error's size
        tol = math.sqrt(3) * run_roundoff(res) + FEW_OPS * whole[k]["max_error_m"]
        assert row["max_error_m"] == pytest.approx(whole[k]["max_error_m"], rel=0, abs=tol)
        assert row["rms_error_m"] == pytest.approx(whole[k]["rms_error_m"], rel=0, abs=tol)
    # the seeds: SeedSequence(seed, spawn_key=(i,)) is the i-th child the old spawn gave
    assert mc._child(9, 3).generate_state(4).tolist() == \
        np.random.SeedSequence(9).spawn(4)[3].generate_state(4).tolist()


def test_turbulence_and_controller_options():
    """Dryden gusts per sample (a seed drawn after every other quantity: the other draws are the
    same as without), the robust law's options carried to every worker as plain data; bad
    values refused by name."""
    from hierlin.studies.montecarlo import MonteCarloSpec, _child, _setup, draw_sample, run_samples
    import dataclasses as dc
    base = MonteCarloSpec(controller="robust", t_end=1.0, rate=100.0, settle=0.5)
    gust = dc.replace(base, turbulence="light", controller_options={"observer_bandwidth": 20.0})
    a, b = draw_sample(base, _child(3, 0)), draw_sample(gust, _child(3, 0))
    assert a == b and "turbulence_seed" in a
    assert _setup(base, 0, 3)[3].aero is None
    aero = _setup(gust, 0, 3)[3].aero
    assert aero.wind.turbulence.seed == a["turbulence_seed"] and aero.wind.turbulence.severity == "light"
    rows = run_samples(dc.asdict(gust), [0, 1], 3)
    assert [r["status"] for r in rows] == ["completed", "completed"]
    calm = run_samples(dc.asdict(dc.replace(gust, turbulence=None)), [0], 3)
    assert calm[0]["max_error_m"] != rows[0]["max_error_m"]
    with pytest.raises(InvalidInputError, match="severity"):
        dc.replace(base, turbulence="gale")
    with pytest.raises(InvalidInputError, match="not options of the 'robust'"):
        dc.replace(base, controller_options={"observer_bandwith": 20.0})
    with pytest.raises(InvalidInputError, match="plain finite data"):
        dc.replace(base, controller_options={"limits": object()})


def test_spec_is_plain_data_and_resumes(tmp_path):
    """Tuples in the options or the reference are the lists the stream reads back, so a resume
    accepts its own stream; NaN options, and delay or limits (the flights have none), are
    refused by name before any flight."""
    import dataclasses as dc
    from hierlin.studies.montecarlo import monte_carlo
    sp = MonteCarloSpec(controller="robust", t_end=0.5, settle=0.25, rate=100.0,
                        controller_options={"integral_window": (0.2,) * 4},
                        reference={"kind": "step", "start": (0.0, 0.0, 0.0), "end": (0.5, 0.0, 0.0), "t0": 0.0,
                                   "duration": 1.0})
    assert sp.controller_options == {"integral_window": [0.2] * 4} and sp.reference["start"] == [0.0] * 3
    p = tmp_path / "s.jsonl"
    first = monte_carlo(sp, 2, executor="serial", stream=p)
    again = monte_carlo(sp, 2, executor="serial", stream=p, resume=True)
    assert again == first
    for bad, match in (({"observer_bandwidth": float("nan")}, "plain finite"), ({"delay": 0.02}, "delay or limits"),
                       ({"observer_bandwidth": -1.0}, "observer_bandwidth")):
        with pytest.raises(InvalidInputError, match=match):
            dc.replace(sp, controller_options=bad)


def test_a_stateful_law_is_one_object_per_thread():
    """Two threads of one process (a Dask worker's) get their own robust law: the rows equal
    the serial ones."""
    from concurrent.futures import ThreadPoolExecutor
    import dataclasses as dc
    from hierlin.studies.montecarlo import run_samples
    sp = dc.asdict(MonteCarloSpec(controller="robust", t_end=1.0, settle=0.5, rate=100.0, noise_position=0.001))
    serial = [run_samples(sp, [i], 4)[0] for i in range(4)]
    with ThreadPoolExecutor(2) as ex:
        threaded = list(ex.map(lambda i: run_samples(sp, [i], 4)[0], range(4)))
    assert threaded == serial
