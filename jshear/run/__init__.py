"""The sweep runner: what runs a model's program, whichever the model (it knows models only
through their protocol, `jshear.models`).

* `sweeps`: `jshear.sweep`, one process (`driver`) or parts on workers (`workers`);
* `driver`: a `Program` run chunk by chunk in one process: batching, member groups,
  checks, resume;
* `workers`: parts of a sweep on worker processes or any executor, retried, merged;
* `program`: `Program` (what a model hands the driver), `Hooks`, `SweepOptions`;
* `options`: the options every sweep shares, and `build` (keyword arguments to a
  model's Program);
* `stopping`: the graceful stop on SIGTERM / SIGINT;
* `compilation`: compile time counted apart, compiled programs kept, the persistent cache;
* `devices`: CPU devices and device groups.
"""
