"""Records that flow between the pipeline's stages."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from sim.records import Episode, Step

THINK_ON, THINK_OFF = "<think_on>", "<think_off>"


def sample_id_of(episode_id: str, step: int) -> str:
    """Stable id of a step sample: the same episode and step always give the same id."""
    return hashlib.sha256(f"{episode_id}/{step}".encode()).hexdigest()[:20]


@dataclass
class StepSample:
    """One step of an episode on its way to a dataset row."""

    sample_id: str
    step: Step
    manoeuvre: str  # the expert's next manoeuvre, from the trajectory label
    think: bool = False  # selected for a chain of thought and, after filtering, still a CoT target
    triggers: tuple[str, ...] = ()
    cot: str = ""
    summary: str = ""
    memory: str = ""  # the episode's linguistic memory before this step
    annotator: str = ""
    cot_dropped_reason: str = ""  # why a selected step's annotation was dropped; "" otherwise

    @property
    def target_text(self) -> str:
        if not self.think:
            return THINK_OFF
        return f"{THINK_ON}<think>{self.cot}</think><summary>{self.summary}</summary>"


@dataclass
class EpisodeSamples:
    episode: Episode
    samples: list[StepSample] = field(default_factory=list)
