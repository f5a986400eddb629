"""The staged-job engine: a graph of stages with hashed inputs, records, skip and resume
(:mod:`~pipelines.engine.graph`), each command run as a logged child process
(:mod:`~pipelines.engine.runner`) that dies with the job (:mod:`~pipelines.engine.guard`).

It knows nothing of what the stages do; :mod:`pipelines.stages` says that. Its only imports
from :mod:`dltpose` are the atomic file write and the error base class."""
