"""privileged_v2 on crafted and synthetic steps: grounded at the visibility threshold, four parts, consistent with
every filter, rooms by identity in memory (one entry per room, replaced on revisit), deterministic per seed."""

from __future__ import annotations

import dataclasses
import re

from synthetic_episodes import CHAIR, SOFA, make_episode

from annotators import build_annotator
from annotators.parse import parse_response
from annotators.privileged_v2 import PrivilegedV2Options, likely_rooms, room_label, write
from annotators.records import named_categories
from filters import Annotation, build_filter, filter_class
from filters.rules import LengthOptions
from navdata.audit.text import four_parts
from navdata.manifest import memory_problem
from navdata.recipe import ThinkSpec
from navdata.stages import Labeling, MemoryBlock, StepExpansion, ThinkSelection
from sim.records import VisibleInstance

LAMP = VisibleInstance("lamp_0", "lamp", "white", "room_1", 35.0, 3.5, 0.02)
PERSON = VisibleInstance("person_1", "person", "red", "room_0", -30.0, 2.5, 0.03, "a red top and blue trousers")


def _filters():
    options = {"think_length": LengthOptions(60, 1500), "summary_length": LengthOptions(20, 400)}
    names = ("format", "think_length", "summary_length", "grounding", "goal_consistency", "expert_agreement",
             "consistency")
    return [build_filter(n, options.get(n) or filter_class(n).Options()) for n in names]


def _labelled(episodes):
    drops = []
    labeling = Labeling(build_annotator("privileged_v2", PrivilegedV2Options()), _filters(), memory_entries=6,
                        window=2, seed=3, on_drop=lambda a, v: drops.append((a, v)))
    items = list(labeling.run(ThinkSelection(ThinkSpec(target_ratio=0.5), 3).run(StepExpansion().run(episodes))))
    return items, labeling, drops


def _requests():
    """Every step of three synthetic episodes as a request, plus crafted views (two rooms, people, empty)."""
    items, labeling, _ = _labelled([make_episode(f"scene_000-objectnav-{i:04d}", steps=24) for i in range(3)])
    base = [labeling._request(item, k, ()) for item in items for k in range(len(item.samples))]
    first = base[12]
    crafted = []
    for seed in range(40):
        for visible in ((CHAIR, SOFA, LAMP), (SOFA, LAMP), (), (CHAIR, PERSON)):
            facts = dataclasses.replace(first.facts, visible=visible,
                                        goal_visible=any(v.instance_id == "chair_1" for v in visible))
            crafted.append(dataclasses.replace(first, facts=facts, seed=seed, seen_before=("bed",)))
    return base + crafted


def test_texts_name_only_what_is_visible_remembered_or_instructed() -> None:
    for request in _requests():
        text = write(request)
        allowed = ({v.category for v in request.facts.visible} | set(request.seen_before)
                   | named_categories(f"{request.instruction} {request.goal_description} {request.goal_category}"))
        assert named_categories(text) <= allowed, text


def test_every_text_passes_every_filter_and_states_the_facts() -> None:
    for request in _requests():
        text = write(request)
        parsed = parse_response(text)
        annotation = Annotation(request, build_annotator("privileged_v2", PrivilegedV2Options()).annotate(
            [request])[0], parsed)
        assert all(f.judge(annotation).keep for f in _filters()), (text, [f.judge(annotation) for f in _filters()])
        assert parsed.decision == request.manoeuvre and parsed.goal_visible == request.facts.goal_visible


def test_the_four_parts_are_there() -> None:
    for request in _requests():
        parts = four_parts(parse_response(write(request)).think)  # the audit reads the reasoning alone
        assert parts["perception"] and parts["decomposition"] and parts["visited"] and parts["action"], write(request)


def test_deterministic_per_seed_and_varied_across_seeds() -> None:
    request = _requests()[-1]
    assert write(request) == write(request)
    assert len({write(dataclasses.replace(request, seed=s)) for s in range(20)}) == 20


def test_rooms_are_named_by_identity_and_priors_come_from_the_layout() -> None:
    assert room_label("bedroom_3") == "bedroom 3" and room_label("living_room_0") == "living room 0"
    assert likely_rooms("toilet") == ["bathroom"] and "kitchen" in likely_rooms("refrigerator")
    facts = dataclasses.replace(_requests()[12].facts, room_id="kitchen_2", room_type="kitchen", visible=(),
                                goal_visible=False, rooms_visited=("bathroom_0", "kitchen_2"),
                                rooms_ruled_out=("bathroom_0",), next_room="office_1", search_reason="prior",
                                exits_open=("kitchen_2>office_1",))
    request = dataclasses.replace(_requests()[12], facts=facts, manoeuvre="forward", stop=False)
    parsed = parse_response(write(request))
    assert parsed.summary.startswith("Kitchen 2") or "kitchen 2" in parsed.summary
    assert "office" in parsed.think.lower() and "bathroom" in parsed.think.lower()


def test_memory_keeps_one_entry_per_room_and_a_revisit_replaces_it() -> None:
    episode = make_episode(steps=30)
    for step in episode.steps[20:]:  # back in the living room
        step.facts = dataclasses.replace(step.facts, room_id="room_0", room_type="living_room")
    items, labeling, drops = _labelled([episode])
    assert not drops
    samples = items[0].samples
    thinking = [s for s in samples if s.think]
    assert {s.step.facts.room_id for s in thinking} == {"room_0", "room_1"}
    last = samples[-1]
    entries = [e for e in last.memory.split("[step ")[1:]]
    assert len(entries) == 2  # one per room, however many summaries each room got
    latest = {s.step.facts.room_id: s for s in thinking if s.step.index < last.step.index}
    for room_id, sample in latest.items():
        assert f"[step {sample.step.index}] {sample.summary}" in last.memory
        assert room_label(room_id) in sample.summary.lower()
    summaries = {s.step.index: s.summary for s in thinking}
    for sample in samples:
        earlier = {k: v for k, v in summaries.items() if k < sample.step.index}
        assert memory_problem(sample.memory, sample.step.index, earlier) is None


def test_memory_block_layouts() -> None:
    block = MemoryBlock(2, by="step")
    assert block.by == "step"
    try:
        MemoryBlock(2, by="scene")
    except ValueError as error:
        assert "by must be one of" in str(error)
    else:
        raise AssertionError("an unknown layout must be refused")


def test_the_room_seen_through_a_doorway_is_not_the_room_stood_in() -> None:
    request = _requests()[12]
    facts = dataclasses.replace(request.facts, room_id="room_0", room_type="living_room", visible=(SOFA, LAMP),
                                goal_visible=False)
    for seed in range(10):
        text = write(dataclasses.replace(request, facts=facts, seed=seed))
        summary = parse_response(text).summary.lower()
        assert summary.startswith(("room 0", "in room 0", "saw", "spotted")) and "lamp" in summary
        assert re.search(r"lamp[^;]* room 1\b", summary), summary  # the lamp is noted with its own room
        assert "room 1" in parse_response(text).think.lower()


def test_the_v3_template_asks_for_the_four_parts_and_its_answers_parse() -> None:
    from annotators.prompt import PromptTemplate

    request = _requests()[12]
    template = PromptTemplate.load("nav_adacot_v3")
    assert template.hash != PromptTemplate.load("nav_adacot_v2").hash
    prompt = template.compose(request, frames=2, hints=True)
    text = prompt.before_images + prompt.after_images
    for part in ("Perception", "Task decomposition", "Visited locations", "Next action", '"wait"', "bedroom 3"):
        assert part in text
    answer = ("<think>I see a red chair ahead. Goal: visible. Decision: forward, toward the chair.</think>"
              "<summary>Room 1: a red chair.</summary>")
    assert parse_response(answer).decision == "forward"
