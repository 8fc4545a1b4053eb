"""`jshear.plan`: from a short pilot sweep, the seeds x run length a target error needs and
what it will cost on this machine."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from jshear import models
from jshear._checks import check_float, check_int
from jshear.io import as_result
from jshear.result import Result


def plan(pilot: Result | str | os.PathLike[str], name: str = "stress", *, target_sem: float,
         discard: float = 0.0, seeds: int | None = None,
         duration: float | None = None) -> dict[str, Any]:
    """Seeds and run length for a target standard error of `mean(name)`, from a pilot.

    The pilot's error at each parameter value is scaled as 1 / sqrt(seeds x recorded
    time), which holds once the recorded time is many correlation times long (so that
    the pilot's time blocks are independent) and the transient is discarded; the worst
    parameter value sets the plan. The cost is the pilot's seconds per member and time
    unit (at the pilot's batch size: bigger batches run faster per member on a CPU, so
    this is an upper estimate for them), plus its preparation per seed (DEM).

    Args:
      pilot: a finished Result (or sweep file path) of the model and parameters to plan.
      name: the record whose mean is wanted.
      target_sem: the standard error wanted (> 0), in the record's units.
      discard: transient left out (time units; the DEM), as in `Result.mean`.
      seeds: fix the seeds and plan the run length; duration: fix the run length (the
        DEM's `duration`, the model's `steps`) and plan the seeds; neither: the pilot's
        seeds.

    Returns:
      dict with "seeds", "duration" (DEM) or "steps" (meso), "sweep_kwargs" (to pass to
      `jshear.sweep` with the pilot's other parameters), "estimated_wall_s",
      "pilot_sem" `[P]`, "predicted_sem" `[P]`, and "assumptions".
    """
    res = as_result(pilot)
    if not res.complete:
        raise ValueError("plan needs a finished pilot sweep (result.complete is False)")
    target = check_float("target_sem", target_sem, minimum=0, min_open=True)
    discard = check_float("discard", discard, minimum=0)
    sem = np.asarray(res.sem(name, discard), dtype=float)
    if not np.all(np.isfinite(sem)):
        raise ValueError(f"the pilot's error of {name!r} is not finite at every parameter value "
                         f"(one seed and one block?); run the pilot with seeds >= 2")
    P, S_p = len(res.param_values), len(res.seeds)
    length_name = models.lookup(res.model, "length_param")
    if not isinstance(length_name, str):
        raise ValueError(f"plan needs the model {res.model!r} (its run-length parameter)")
    # The run length counts the warm-up (the model's burn-in; the DEM has none, its
    # preparation is apart), in the records' time units.
    warmup = res.warmup_time
    total = float(res.params[length_name])
    unrecorded = warmup + discard
    integer = isinstance(res.params[length_name], int)
    recorded_p = total - unrecorded
    if recorded_p <= 0:
        raise ValueError(f"discard={discard} leaves nothing of the pilot's {length_name}")
    # seeds x recorded time needed, from the worst parameter value.
    need = S_p * recorded_p * float(np.max(sem) / target) ** 2
    if seeds is not None and duration is not None:
        raise ValueError("give seeds or duration to plan the other, not both")
    if duration is not None:
        length = check_float(length_name if not integer else "duration (steps)", duration,
                             minimum=unrecorded, min_open=True)
        n_seeds = max(2, math.ceil(need / (length - unrecorded)))
    else:
        n_seeds = S_p if seeds is None else check_int("seeds", seeds, minimum=2)
        # The recorded part rounded up (3 digits; whole steps), so that a pilot already
        # better than the target still gets a run that records something.
        recorded = max(need / n_seeds, res.time_per_record)
        if integer:
            length = math.ceil(unrecorded + recorded)
        else:
            digits = 10.0 ** (math.floor(math.log10(recorded)) - 2)
            length = float(f"{unrecorded + math.ceil(recorded / digits) * digits:.12g}")
    predicted = sem * np.sqrt(S_p * recorded_p / (n_seeds * (length - unrecorded)))

    t = res.timing
    init_phase, _, run_phase = res.phases
    per_member_time = t.get(f"{run_phase}_s", 0.0) / (P * S_p * (total - warmup))
    init_per_seed = t.get(f"{init_phase}_s", 0.0) / S_p
    wall = (per_member_time * P * n_seeds * length + init_per_seed * n_seeds
            + t.get("compile_s", 0.0))
    kwargs = {"seeds": n_seeds, length_name: length}
    return {"seeds": n_seeds, length_name: length, "sweep_kwargs": kwargs,
            "estimated_wall_s": wall, "pilot_sem": sem, "predicted_sem": predicted,
            "assumptions": ("error ~ 1/sqrt(seeds x recorded time) from the pilot's worst "
                            "parameter value; cost at the pilot's batch size on this machine")}

