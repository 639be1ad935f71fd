"""`cell run`'s line per trial: the failure reason is shown in whole words, never cut mid-word."""

from __future__ import annotations

import re

import pytest

from cell.commands.run import _trial_line
from tasks.grasp import TrialOutcome

DETAIL = ("grasp took longer than its 5 s timeout (approach was stopped by the state's timeout); the arm stopped "
          "312.4 mm from the pre-grasp pose while the gripper held nothing")


def _detail_shown(line: str) -> str:
    return re.search(r"timeout in grasp \((.*)\)  ", line).group(1)


@pytest.mark.parametrize("detail", [DETAIL, DETAIL[:95], "x" * 150, "short reason"])
def test_the_reason_is_cut_only_between_words(detail):
    """A long detail ends at a word boundary with "..."; a short one is shown whole; a single overlong
    word is kept whole rather than cut."""
    o = TrialOutcome(trial=3, target="cup", scene="single", reason="timeout", reason_state="grasp",
                     reason_detail=detail, final_state="failed", duration_s=6.0, motion_s=5.0, compute_s=0.2)
    shown = _detail_shown(_trial_line(o))
    if shown.endswith(" ..."):
        kept = shown[: -len(" ...")]
        assert detail.startswith(kept) and detail[len(kept)] in " ,;:(", (kept, detail)
        assert len(shown) <= 104
    else:
        assert shown == detail
    words = set(detail.split())
    assert all(w in words for w in shown.split() if w != "...")
