"""gimbal-mc campaigns: the campaign spec (:mod:`jobs.spec`) and its sample table
(:mod:`jobs.sampling`)."""

from gimbal_mc.jobs.sampling import chunks, draw
from gimbal_mc.jobs.spec import (Adaptive, CampaignSpec, Correlation, Requirement, SpecFileError, load_spec,
                       parse_requirement)

__all__ = ["CampaignSpec", "Correlation", "Requirement", "Adaptive", "SpecFileError", "load_spec",
           "parse_requirement", "draw", "chunks"]
