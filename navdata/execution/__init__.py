"""Running a build's work units: one unit's pipeline (`units`), the executors that run units in this process, in
worker processes or on Ray (`executors`), and the actor pool for model-backed annotators (`annotator_pool`)."""
