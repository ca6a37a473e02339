"""Pure computation on numpy arrays: no Celery, no SQLAlchemy here.

Modules: ``io`` (reading and validating prompts), ``normals``, ``segment/`` and
``generate/`` (plugin registries), ``retrieve`` (pose), ``assemble`` (GLB/OBJ/PLY),
``metrics``, ``samples`` (procedural test objects), ``stages`` (the job's stage functions).
"""
