"""Fleet-sized ensembles: the ensemble cost and its adjoint gradient on a Dask cluster.

>>> with DaskBackend("local:4") as backend:          # or "tcp://scheduler:8786"
...     cost = backend.build(Combined(), "fleet/*.parquet", Q="auto", Rbar=1e-3)
...     J, g_theta, g_q0 = cost.value_and_grad(theta, q0)

The cost is Σ over shards of each shard's OutputErrorCost (kept in worker memory
between iterations) plus the prior, added once here.  :class:`EnsembleCost` has the
OutputErrorCost interface, so identification's ``Variables`` and optimizers use it
unchanged.  See docs/distributed.md.
"""

from shiftlab.distributed.backend import (
    Arrays,
    DaskBackend,
    DaskExecutor,
    LocalBackend,
    LocalExecutor,
    auto_Q,
    build_cost,
    make_backend,
    parse_scheduler,
)
from shiftlab.distributed.cost import EnsembleCost, IncompleteReduction

__all__ = ["Arrays", "DaskBackend", "DaskExecutor", "EnsembleCost", "IncompleteReduction",
           "LocalBackend", "LocalExecutor", "auto_Q", "build_cost", "make_backend",
           "parse_scheduler"]
