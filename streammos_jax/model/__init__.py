"""StreamMOS network (SPEC 3-5): projections, blocks, deformable attention, streaming API."""
from streammos_jax.model.streammos import (StreamMOS, abstract_variables, build_model,
                                           count_params, init_variables, initial_memory,
                                           stream_scan, stream_step)

__all__ = ["StreamMOS", "abstract_variables", "build_model", "count_params", "init_variables",
           "initial_memory", "stream_scan", "stream_step"]
