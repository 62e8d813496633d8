"""The filters that ship with navdata, by name and the module that registers each (imported on first use)."""

BUILTIN_FILTERS = {
    "format": "filters.rules",
    "think_length": "filters.rules",
    "summary_length": "filters.rules",
    "grounding": "filters.rules",
    "goal_consistency": "filters.rules",
    "expert_agreement": "filters.agreement",
    "consistency": "filters.consistency",
}
