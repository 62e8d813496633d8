"""Filters on crafted annotations: each kind of bad output is dropped with the right reason; good output kept."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_episodes import make_episode, trajectory

from annotators import build_annotator
from annotators.parse import parse_response
from annotators.privileged import PrivilegedOptions
from annotators.records import STOP, TURN_LEFT, WAIT, AnnotationResponse, expert_manoeuvre, named_categories
from filters import Annotation, build_filter, filter_class, filter_names
from filters.rules import LengthOptions
from navdata.recipe import ThinkSpec
from navdata.stages import Labeling, StepExpansion, ThinkSelection

GOOD = ("<think>I am looking for a chair. I can see a red chair ahead. Goal: visible. "
        "The way ahead is open. Decision: forward.</think><summary>Bedroom with a red chair ahead.</summary>")


def _chain():
    options = {"think_length": LengthOptions(60, 1500), "summary_length": LengthOptions(20, 400)}
    names = ("format", "think_length", "summary_length", "grounding", "goal_consistency", "expert_agreement")
    return [build_filter(n, options.get(n) or filter_class(n).Options()) for n in names]


def _labelled(episodes, filters=None, annotator=None):
    drops = []
    labeling = Labeling(annotator or build_annotator("privileged", PrivilegedOptions()), filters or _chain(),
                        memory_entries=4, window=2, seed=5, on_drop=lambda a, v: drops.append((a, v)))
    items = list(labeling.run(ThinkSelection(ThinkSpec(), 5).run(StepExpansion().run(episodes))))
    return items, labeling, drops


@pytest.fixture
def chair_in_view() -> Annotation:
    """A request at step 12 of the synthetic episode (red chair ahead, goal visible, expert goes forward)."""
    items, labeling, _ = _labelled([make_episode()])
    episode = items[0]
    request = labeling._request(episode, 12, ("sofa",))
    return Annotation(request, AnnotationResponse(request.request_id, GOOD), parse_response(GOOD))


def _judge(annotation: Annotation, text: str, error: str | None = None):
    crafted = Annotation(annotation.request, AnnotationResponse(annotation.request.request_id, text, error),
                         parse_response(text if error is None else ""))
    for judge in _chain():
        verdict = judge.judge(crafted)
        if not verdict.keep:
            return verdict
    return None


def test_good_annotation_passes_every_filter(chair_in_view: Annotation) -> None:
    assert _judge(chair_in_view, GOOD) is None


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("I am looking for a chair. Decision: forward.", "missing_think"),
        ("<think>I see a red chair ahead. Goal: visible. Decision: forward.</think>", "missing_summary"),
        ("<think>a <think>nested</think> one</think><summary>x</summary>", "unbalanced_tags"),
        ("<think>Goal: visible. Decision: forward.<summary>Bedroom.</summary>", "unbalanced_tags"),
        ("<think>  </think><summary>Bedroom with a chair.</summary>", "empty_think"),
        ("<think>Short. Goal: visible. Decision: forward.</think><summary>Bedroom, red chair.</summary>",
         "think_too_short"),
        (GOOD.replace("Bedroom with a red chair ahead.", "Room."), "summary_too_short"),
        (GOOD.replace("I can see a red chair ahead.", "I can see a red chair next to a toilet."),
         "hallucinated_object"),
        (GOOD.replace("summary>Bedroom", "summary>Bedroom with a television"), "hallucinated_object"),
        (GOOD.replace("Goal: visible.", "Goal: not visible."), "goal_contradiction"),
        (GOOD.replace("Goal: visible. ", ""), "goal_status_missing"),
        (GOOD.replace("Decision: forward.", "Decision: turn left."), "wrong_manoeuvre"),
        (GOOD.replace("Decision: forward.", "Decision: wait."), "wrong_manoeuvre"),
        (GOOD.replace("Decision: forward.", "Decision: stop."), "premature_stop"),
        (GOOD.replace("Decision: forward.", "I will go on."), "decision_missing"),
    ],
)
def test_bad_annotations_drop_with_the_right_reason(chair_in_view: Annotation, text: str, reason: str) -> None:
    verdict = _judge(chair_in_view, text)
    assert verdict is not None and verdict.reason == reason
    assert reason in filter_class(verdict.filter).reasons


def test_remembered_objects_are_grounded(chair_in_view: Annotation) -> None:
    text = GOOD.replace("ahead.", "ahead. Earlier I passed a couch.")  # a sofa was seen before
    assert _judge(chair_in_view, text) is None


def test_a_failed_annotator_call_is_never_content(chair_in_view: Annotation) -> None:
    verdict = _judge(chair_in_view, GOOD, error="HTTP 503")
    assert verdict.reason == "annotator_error"


def test_scores_are_reported_for_offline_retuning(chair_in_view: Annotation) -> None:
    text = GOOD.replace("I can see a red chair ahead.", "I see a bed, a toilet and a lamp.")
    verdict = build_filter("grounding", filter_class("grounding").Options()).judge(
        Annotation(chair_in_view.request, chair_in_view.response, parse_response(text)))
    assert (verdict.score, verdict.detail) == (3.0, "bed,lamp,toilet")
    relaxed = build_filter("grounding", filter_class("grounding").Options(max_ungrounded=3))
    assert relaxed.judge(Annotation(chair_in_view.request, chair_in_view.response, parse_response(text))).keep


def test_expert_manoeuvre_from_the_trajectory() -> None:
    assert expert_manoeuvre(trajectory(0.0), stop=False) == "forward"
    assert expert_manoeuvre(trajectory(60.0), stop=False) == TURN_LEFT
    assert expert_manoeuvre(trajectory(-60.0), stop=False) == "turn right"
    assert expert_manoeuvre(trajectory(0.0), stop=True) == STOP
    # standing still mid-episode is waiting; only the step that ends the episode stops
    assert expert_manoeuvre(trajectory(0.0)[:0], stop=False) == WAIT
    assert expert_manoeuvre(np.zeros((8, 3), np.float32), stop=False) == WAIT
    assert expert_manoeuvre(np.zeros((8, 3), np.float32), stop=True) == STOP
    assert expert_manoeuvre(np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 1.0]], np.float32), stop=False) == TURN_LEFT


def test_a_turn_label_never_contradicts_where_the_trajectory_goes() -> None:
    """Heading one way while ending up on the other side (a swerve) is labelled by the side the robot goes to."""
    swerve_right = np.array([[0.3, -0.05, 0.1], [0.6, -0.2, 0.4]], np.float32)  # heading left, moving right
    swerve_left = np.array([[0.3, 0.05, -0.1], [0.6, 0.2, -0.4]], np.float32)
    assert expert_manoeuvre(swerve_right, stop=False) == "turn right"
    assert expert_manoeuvre(swerve_left, stop=False) == TURN_LEFT
    drift = np.array([[0.3, 0.0, 0.0], [0.6, 0.15, 0.0]], np.float32)  # straight heading, ends 15 cm left
    assert expert_manoeuvre(drift, stop=False) == TURN_LEFT


def test_privileged_annotations_pass_and_memory_accumulates() -> None:
    items, labeling, drops = _labelled([make_episode(f"scene_000-objectnav-{i:04d}", steps=30) for i in range(3)])
    assert not drops
    samples = items[0].samples
    thinking = [s for s in samples if s.think]
    assert len(thinking) == round(0.16 * 30)
    assert all(s.target_text.startswith("<think_on><think>") and s.annotator.startswith("privileged@")
               for s in thinking)
    assert all(s.target_text == "<think_off>" for s in samples if not s.think)
    first, second = thinking[0], thinking[1]
    assert first.memory == "" and f"[step {first.step.index}] {first.summary}" in second.memory
    # the first summary stays in memory until four later ones (memory_entries=4) have pushed it out
    until = thinking[4].step.index + 1 if len(thinking) > 4 else len(samples)
    assert all(f"[step {first.step.index}]" in s.memory for s in samples[first.step.index + 1 : until])
    assert len(thinking) <= 4 or all(f"[step {first.step.index}]" not in s.memory for s in samples[until:])
    for block in labeling.blocks():
        counters = block.counters
        assert counters.total == counters.forwarded + counters.dropped


def test_phrasing_varies_with_the_seed_but_is_deterministic() -> None:
    texts = {s.cot for items in (_labelled([make_episode(f"e{i}")])[0] for i in range(6)) for s in items[0].samples
             if s.think and s.step.index == 0}
    assert len(texts) > 1
    again = _labelled([make_episode("e0")])[0][0].samples[0].cot
    assert again == _labelled([make_episode("e0")])[0][0].samples[0].cot


class _WrongTurns:
    """An annotator that always says 'turn left' (for a stage-level test)."""

    def __init__(self) -> None:
        self.inner = build_annotator("privileged", PrivilegedOptions())
        self.identity = self.inner.identity

    def annotate(self, requests):
        return [dataclasses.replace(r, text=r.text.replace(f"Decision: {q.manoeuvre}", "Decision: turn left"))
                for q, r in zip(requests, self.inner.annotate(requests), strict=True)]


def test_dropped_steps_stay_in_the_episode_marked_and_not_supervised() -> None:
    items, labeling, drops = _labelled([make_episode(steps=30)], annotator=_WrongTurns())
    samples = items[0].samples
    assert len(samples) == 30
    dropped = [s for s in samples if s.cot_dropped_reason]
    assert dropped and all(s.cot_dropped_reason == "wrong_manoeuvre" for s in dropped)
    assert all(not s.think and s.target_text == "<think_off>" and s.cot == "" for s in dropped)
    assert len(drops) == len(dropped)
    agreement = next(b for b in labeling.blocks() if b.name == "filter:expert_agreement")
    assert agreement.counters.dropped_by_reason["wrong_manoeuvre"] == len(dropped)
    kept = [s for s in samples if s.think]
    assert all(s.manoeuvre == TURN_LEFT for s in kept)


def test_vocabulary_covers_the_simulator_catalog() -> None:
    from sim.catalog import CATEGORIES, CATEGORY_NAMES

    for category in CATEGORIES:
        assert named_categories(category.replace("_", " ")) == {category}
        assert named_categories(CATEGORY_NAMES[category]) == {category}


def test_every_registered_filter_declares_its_reasons() -> None:
    assert {"format", "grounding", "goal_consistency", "expert_agreement"} <= set(filter_names())
    for name in filter_names():
        assert filter_class(name).reasons


def test_privileged_reasoning_says_what_the_search_ruled_out_and_where_it_goes(chair_in_view: Annotation) -> None:
    facts = dataclasses.replace(chair_in_view.request.facts, visible=(), goal_visible=False, room_id="room_0",
                                rooms_ruled_out=("kitchen_0", "room_0"), next_room="bedroom_1", search_reason="prior")
    request = dataclasses.replace(chair_in_view.request, facts=facts)
    (response,) = build_annotator("privileged", PrivilegedOptions()).annotate([request])
    parsed = parse_response(response.text)
    assert "the kitchen and the room" in parsed.think.lower() and "the bedroom" in parsed.think
    assert "searched without finding it: the kitchen and the room" in parsed.summary
    assert _judge(Annotation(request, response, parsed), response.text) is None  # grounded, consistent, agreeing
    shortest = dataclasses.replace(request, facts=dataclasses.replace(facts, rooms_ruled_out=(), next_room="",
                                                                      search_reason=""))
    (plain,) = build_annotator("privileged", PrivilegedOptions()).annotate([shortest])
    assert "searched" not in plain.text and "head for" not in plain.text


@pytest.mark.parametrize(
    ("text", "stop", "visible", "reason"),
    [
        (GOOD.replace("The way ahead is open.", "I have arrived, so I stop."), False, None, "stop_wording_on_non_stop"),
        (GOOD.replace("Goal: visible.", "Goal: not visible.").replace("Decision: forward.", "Decision: stop."),
         True, (), "stop_goal_not_visible"),
        (GOOD.replace("I can see a red chair ahead.", "Judging by the furniture, this is the bedroom. I see only walls "
                      "and floor."), False, None, "room_claim_empty_view"),
        (GOOD.replace("I can see a red chair ahead.", "Judging by the furniture, this is the bedroom."), False,
         "other_room", "room_claim_unsupported"),
        (GOOD.replace("I can see a red chair ahead.", "Nothing notable is here."), False, None,
         "empty_view_contradicted"),
    ],
)
def test_consistency_drops_contradictions_with_the_right_reason(chair_in_view: Annotation, text: str, stop: bool,
                                                                 visible: object, reason: str) -> None:
    request = chair_in_view.request
    facts = request.facts
    if visible == ():
        facts = dataclasses.replace(facts, visible=(), goal_visible=False)
    elif visible == "other_room":  # the only thing in view stands in another room than the robot
        facts = dataclasses.replace(facts, visible=tuple(dataclasses.replace(v, room_id="elsewhere")
                                                         for v in facts.visible))
    crafted = dataclasses.replace(request, facts=facts, stop=stop)
    verdict = build_filter("consistency", filter_class("consistency").Options()).judge(
        Annotation(crafted, AnnotationResponse(crafted.request_id, text), parse_response(text)))
    assert not verdict.keep and verdict.reason == reason
    assert reason in filter_class("consistency").reasons


def test_consistency_keeps_a_consistent_text(chair_in_view: Annotation) -> None:
    assert build_filter("consistency", filter_class("consistency").Options()).judge(chair_in_view).keep
