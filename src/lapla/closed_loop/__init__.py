"""The embedded closed-loop harness: it plays AlpaSim's role for the ``eval_closed`` stages.

MetaDrive steps the world at 10 Hz, our camera rig renders the views, and every replanning step
the runtime calls the planner server over gRPC exactly as AlpaSim does (images, egomotion, route,
then ``drive``); a pure-pursuit + speed-PID controller tracks the returned trajectory.

scenarios  the versioned scenario file (pydantic) and its generator
runtime    MetaDrive + rig + the AlpaSim-style calls; one scenario -> per-step records
controller pure pursuit + speed PID
metrics    at-fault collision from boxes, off-road, route completion, success, comfort
report     per-scenario rows -> the aggregate rows, table.md, metrics.json
gif        top-down rollout GIFs with the plan drawn
"""
