"""Evaluation: open-loop planning metrics (:mod:`lapla.eval.open_loop`) and their file front end
(:mod:`lapla.eval.metrics_cli`)."""
