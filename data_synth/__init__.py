"""Synthetic datasets of rendered spheres with known ground truth (``python -m data_synth``).

``generate(out, n, seed, preset=...)`` renders ``n`` samples into a folder: per view an
EXR image (float32, the scene JSON in its header), a PNG with ``bits=8``, the scene as
JSON, and a ``manifest.json`` with the settings, checksums and the ground truth in the
parameter names of ``diffshade fit``. The same seed gives the same bytes.
``load(folder)`` reads it back, checking every file.

Presets (see ``data_synth._presets``): ``general``, ``lecture``, ``attenuation`` and
``nested``. Noise (``data_synth._noise``) is applied to the whole image, background
included.
"""

from ._generate import Summary as Summary
from ._generate import generate as generate
from ._generate import make_settings as make_settings
from ._load import Dataset as Dataset
from ._load import Sample as Sample
from ._load import View as View
from ._load import load as load
from ._manifest import FORMAT as FORMAT
from ._manifest import DatasetError as DatasetError
from ._noise import Noise as Noise
from ._noise import add_noise as add_noise
from ._noise import parse_noise as parse_noise
from ._presets import MODELS as MODELS
from ._presets import PRESETS as PRESETS
from ._truth import truth_of as truth_of
from ._truth import with_truth as with_truth
