"""The multimodal sequence X = [V_{-H..0}, A_{-P..-1}, R, N, P, Q] of one planning moment.

======  ===========================================  ===================================================
part    length (tiny default)                        content
======  ===========================================  ===================================================
V       (H+1) * C * rows * (cols + 1)  (2*4*42=336)  Emu3 visual token ids of every camera view, time-
                                                     major (oldest frame first, cameras in schema order),
                                                     one end-of-line token after each row
A       P (4)                                        phi_hist(z_q,t) of the ego-history features, spliced
                                                     in as embeddings
R       vla.route_tokens (8; 0 = the paper's)       phi_route of the route points 5, 10, .. m ahead
                                                     (lapla.data.route), masked out without a route
N       L_N (padded to the longest command)          navigation instruction (command + planning task)
P       T = F (6)                                    learnable action queries <act_0..T-1>
Q       <= vqa_max_tokens, training only             "Question: ... Answer: ..." pairs; loss on answers
======  ===========================================  ===================================================

Every part before Q has a fixed length, so the action queries sit at the same positions in every
sample; Q is right-padded. The causal mask keeps Q invisible to the queries.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from lapla.data.schema import COMMANDS
from lapla.prior.features import features_from_poses

COMMAND_TEXT = {"left": "turn left", "straight": "go straight", "right": "turn right"}
IGNORE = -100


@dataclass(frozen=True)
class SequenceLayout:
    n_visual: int
    n_history: int
    n_instruction: int
    n_queries: int
    vqa_max_tokens: int
    n_route: int = 0

    @property
    def query_start(self) -> int:
        return self.n_visual + self.n_history + self.n_route + self.n_instruction

    @property
    def prefix_length(self) -> int:
        return self.query_start + self.n_queries

    def to_dict(self) -> dict:
        return {**asdict(self), "query_start": self.query_start, "prefix_length": self.prefix_length}


def history_features(ego_history: np.ndarray, history_valid: np.ndarray) -> np.ndarray:
    """(P+1, 3) poses -> (P, 3) prior features (dx, dy, theta), zero where a pose is missing."""
    feat = features_from_poses(torch.from_numpy(np.array(ego_history, np.float32))).numpy()
    valid = np.asarray(history_valid, bool)
    ok = valid[1:] & valid[:-1]
    feat[~ok] = 0.0
    return feat


def instruction_text(template: str, command: int, seconds: float) -> str:
    return template.format(command=COMMAND_TEXT[COMMANDS[int(command)]], seconds=seconds)


def instruction_table(tokenizer, template: str, seconds: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Token ids (3, L_N) and mask of the instruction of each command, right-padded."""
    ids = [
        tokenizer(instruction_text(template, c, seconds), add_special_tokens=False)["input_ids"]
        for c in range(len(COMMANDS))
    ]
    n = max(map(len, ids))
    table = torch.full((len(ids), n), tokenizer.pad_token_id, dtype=torch.long)
    mask = torch.zeros((len(ids), n), dtype=torch.long)
    for i, row in enumerate(ids):
        table[i, : len(row)] = torch.tensor(row)
        mask[i, : len(row)] = 1
    return table, mask


def vqa_tokens(tokenizer, pairs: list[tuple[str, str]], max_tokens: int) -> tuple[list[int], list[int]]:
    """Ids and labels of the VQA suffix: labels are the answer tokens (and their EOS), IGNORE
    elsewhere; truncated to ``max_tokens``."""
    ids: list[int] = []
    labels: list[int] = []
    for q, a in pairs:
        qi = tokenizer(f" Question: {q} Answer:", add_special_tokens=False)["input_ids"]
        ai = tokenizer(f" {a}", add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
        ids += qi + ai
        labels += [IGNORE] * len(qi) + ai
    return ids[:max_tokens], labels[:max_tokens]
