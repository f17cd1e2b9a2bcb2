"""The ``lapla-planner`` MLflow pyfunc model (an MLflow "model from code": this file is stored
with the model and run at load time; nothing is unpickled). Its one artifact, ``planner``, is the
exported planner directory (``Planner.load`` checks the prior's sha256), and it needs the lapla
package installed.

Input: one row per observation, columns
    images          list of (H+1) x C encoded PNG/JPEG images, base64 strings (or raw bytes from
                    Python), oldest frame first, cameras in the planner's layout order
    ego_history     (P+1) x 3 poses [x, y, heading] in the current ego frame, current last
    command         "left" | "straight" | "right" (or "0" / "1" / "2")
    history_valid   optional, P+1 booleans
    route           optional, R x 2 route points [x, y] every 5 m from 5 m ahead, ego frame
                    (lapla.data.route.route_points); absent: no route (the route tokens are masked)
Output: one row per observation, columns ``plan`` (T x 3) and ``candidates`` (N x T x 3).

    model = mlflow.pyfunc.load_model("models:/lapla-planner@champion")
    model.predict(pandas.DataFrame([{"images": [...], "ego_history": [...], "command": "straight"}]))
"""

from __future__ import annotations

import base64

import mlflow
import numpy as np


def _image(value) -> bytes:
    if isinstance(value, str):
        return base64.b64decode(value, validate=True)
    return bytes(value)


def _nested(value) -> list:
    """A numpy object array of arrays (what schema enforcement hands over) -> nested lists."""
    if isinstance(value, np.ndarray):
        return [_nested(v) for v in value] if value.dtype == object else value.tolist()
    if isinstance(value, (list, tuple)):
        return [_nested(v) for v in value]
    return value


def observation(row: dict) -> dict:
    """One input row -> the ``Planner.plan`` observation."""
    from lapla.data.schema import COMMANDS

    command = row["command"]
    if isinstance(command, str) and command.isdigit():
        command = int(command)
    if isinstance(command, str) and command not in COMMANDS:
        raise ValueError(f"command = {command!r}: expected one of {list(COMMANDS)} or 0..{len(COMMANDS) - 1}")
    obs = {
        "images": [_image(v) for v in row["images"]],
        "ego_history": np.asarray(_nested(row["ego_history"]), np.float32),
        "command": command,
    }
    valid = row.get("history_valid")
    if valid is not None and not (isinstance(valid, float) and np.isnan(valid)):
        obs["history_valid"] = np.asarray(_nested(valid), bool)
    route = row.get("route")
    if route is not None and not (isinstance(route, float) and np.isnan(route)):
        obs["route"], obs["route_valid"] = np.asarray(_nested(route), np.float32), True
    return obs


class PlannerModel(mlflow.pyfunc.PythonModel):
    def load_context(self, context):
        from lapla.vla.planner import Planner

        self.planner = Planner.load(context.artifacts["planner"])

    def predict(self, context, model_input, params=None):
        import pandas as pd

        rows = model_input.to_dict("records") if isinstance(model_input, pd.DataFrame) else list(model_input)
        out = []
        for row in rows:
            result = self.planner.plan(observation(row))
            out.append(
                {
                    "plan": result["plan"].astype(float).tolist(),
                    "candidates": result["candidates"].astype(float).tolist(),
                }
            )
        return pd.DataFrame(out, columns=["plan", "candidates"])


mlflow.models.set_model(PlannerModel())
