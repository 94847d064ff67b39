import numpy as np
import pytest

from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo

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
        dask_rows = monte_carlo(SPEC, 4, seed=11, executor="dask", scheduler=client)
    assert dask_rows == monte_carlo(SPEC, 4, seed=11, executor="serial")


def test_cli_montecarlo(tmp_path, capsys):
    from hierlin.cli import main

    assert main(["montecarlo", "--n", "2", "--t-end", "1.0", "--rate", "100", "--executor", "serial",
                 "--out", str(tmp_path)]) == 0
    assert "2/2 completed" in capsys.readouterr().out
    assert len((tmp_path / "montecarlo.csv").read_text().splitlines()) == 3
