"""Object models (mm), symmetries and surface samples."""

from surfemb_core.objects.model import (
    ObjectModel,
    load_bop_models,
    load_mesh,
    load_object,
    load_objects,
    load_objects_yaml,
    make_object,
)
from surfemb_core.objects.sampling import (
    SurfaceSamples,
    default_cache_dir,
    even_surface_samples,
    nn_distance_cv,
    uniform_surface_samples,
)
from surfemb_core.objects.symmetry import ContinuousSymmetry, Symmetries

__all__ = [
    "ContinuousSymmetry",
    "ObjectModel",
    "SurfaceSamples",
    "Symmetries",
    "default_cache_dir",
    "even_surface_samples",
    "load_bop_models",
    "load_mesh",
    "load_object",
    "load_objects",
    "load_objects_yaml",
    "make_object",
    "nn_distance_cv",
    "uniform_surface_samples",
]
