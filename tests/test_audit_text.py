"""The audit's text figures on hand-worked examples: skeletons, size-matched distinct-n, four parts, contradictions."""

from __future__ import annotations

from navdata.audit.text import (
    contradiction_figures,
    coverage,
    four_parts,
    reference_distinct,
    size_matched_distinct,
    skeleton,
    skeleton_figures,
)


def test_skeletons_replace_objects_rooms_colours_numbers_and_lists() -> None:
    assert skeleton("I can see a red chair on the left and a blue sofa ahead.") == "i can see THINGS."
    assert skeleton("The kitchen 2 is 3.5 m away.") == "the ROOM is NUM m away."
    texts = ["I see a red chair. Goal: visible.", "I see a blue bed. Goal: visible.", "I am in the kitchen."]
    figures = skeleton_figures(texts, top=1)
    # skeletons: "i see THING." (2), "goal: visible." (2), "i am in the ROOM." (1); the top one covers 2 of 5
    assert (figures["sentences"], figures["skeletons"], figures["top_share"]) == (5, 3, 0.4)


def test_size_matched_distinct_counts_only_the_first_words() -> None:
    texts = ["a b a b a", "c d e f g"]
    figures = size_matched_distinct(texts, n_words=7)  # a b a b a | c d
    assert figures["words"] == 7
    assert figures["distinct_1"] == 4 / 7  # a b c d over 7 words
    assert figures["distinct_2"] == 3 / 5  # (a b) (b a) (a b) (b a) (c d), none across the two texts
    assert figures["distinct_3"] == 2 / 3  # (a b a) (b a b) (a b a)
    reference = reference_distinct(100)
    assert reference["words"] == 100 and reference["distinct_1"] > 0.3


def test_four_parts_and_an_action_reason_tied_to_the_scene() -> None:
    templated = ("I am in the kitchen. I see a chair. Goal: visible. The path continues straight ahead. "
                 "Decision: forward.")
    teaching = ("I see a chair on my left. Chairs are usually in an office. I have already searched bedroom 1. "
                "Goal: visible. Decision: turn left, toward the chair.")
    assert four_parts(templated) == {"perception": True, "decomposition": False, "visited": False, "action": False}
    assert all(four_parts(teaching).values())
    rows = [{"task": "objectnav", "memory": "", "stop": False}, {"task": "objectnav", "memory": "[step 1] x",
                                                                  "stop": False}]
    figures = coverage([(templated, rows[0]), (teaching, rows[1])])
    assert figures["visited"] == {"applies": 1, "present": 1, "rate": 1.0}
    assert figures["decomposition"]["rate"] == 0.5


def test_contradiction_counts() -> None:
    rows = [{"task": "objectnav", "stop": True}, {"task": "objectnav", "stop": False}, {"task": "track", "stop": True}]
    texts = ["Goal: not visible. I am where I need to be, so I stop. Decision: stop.",
             "Judging by the furniture, this is the bathroom. I see only walls and floor. I have arrived, so I stop.",
             "Goal: not visible. Decision: stop."]
    figures = contradiction_figures(list(zip(texts, rows, strict=True)))
    assert figures == {"texts": 3, "with_any": 2, "stop_goal_not_visible": 1, "stop_wording_on_non_stop": 1,
                       "room_claim_empty_view": 1}


def test_samples_spread_over_task_and_trigger() -> None:
    import random

    from navdata.audit.dataset import AnnotationView
    from navdata.audit.report import _stratified

    rows = [{"task": t, "think_triggers": [g]} for t in ("objectnav", "track") for g in ("stop", "branch")
            for _ in range(25)]
    views = [AnnotationView(i, True, "x", "y", "forward") for i in range(len(rows))]
    picked = _stratified(views, rows, 4, random.Random(0))
    assert len({(rows[v.index]["task"], rows[v.index]["think_triggers"][0]) for v in picked}) == 4
    assert _stratified(views, rows, 4, random.Random(0)) == picked


def test_memory_figures_count_revisits_of_searched_rooms() -> None:
    from navdata.audit.text import memory_figures

    def row(episode: str, step: int, summary: str, memory: str, think: bool = True) -> dict:
        return {"episode_id": episode, "think": think, "summary": summary if think else "", "memory": memory}

    k = "[step 1] Kitchen 0: a sink; searched, no toilet."
    o = "[step 4] Office 0: a table; no toilet seen yet."
    rows = [
        row("e1", 1, "Kitchen 0: a sink; searched, no toilet.", ""),
        row("e1", 2, "Kitchen 0: a sink; searched, no toilet.", k),  # still in the kitchen: not a revisit
        row("e1", 4, "Office 0: a table; no toilet seen yet.", k),
        row("e1", 6, "Kitchen 0: a sink; searched, no toilet.", f"{k} {o}"),  # back in the searched kitchen
        row("e1", 7, "", f"{k} {o}", think=False),
        row("e2", 1, "Bathroom 1: bare walls; ruled out, the chair is not here.", ""),
        row("e2", 3, "In bedroom 2 I saw a chair; the chair is here, 1.0 m away.",
            "[step 1] Bathroom 1: bare walls; ruled out, the chair is not here."),
    ]
    figures = memory_figures(rows)
    assert figures["episodes"] == 2 and figures["entries_max"] == 2 and figures["same_room_twice"] == 0
    assert figures["rooms_noted_searched"] == 2  # kitchen 0 (e1), bathroom 1 (e2)
    assert figures["searched_rooms_revisited"] == 1 and figures["revisits_avoided"] == 0.5
    assert figures["rooms_named_mean"] == 1.5 and figures["searched_notes"] == 2
    assert memory_figures([])["revisits_avoided"] is None
