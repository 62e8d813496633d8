"""The annotators that ship with navdata, by name and the module that registers each (imported on first use)."""

BUILTIN_ANNOTATORS = {
    "openai": "annotators.openai_compat",
    "privileged": "annotators.privileged",
    "privileged_v2": "annotators.privileged_v2",
    "transformers": "annotators.transformers_local",
}
