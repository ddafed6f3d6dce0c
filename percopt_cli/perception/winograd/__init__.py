"""The ``winograd`` inference backend: the network's 3x3 convolutions by Winograd's minimal filtering.

A 3x3 convolution computes each 4 x 4 block of its output from a 6 x 6 block of its input.
Winograd's F(4x4, 3x3) (Lavin and Gray 2016, "Fast algorithms for convolutional neural
networks") does that with 36 products per input and output channel instead of 144: the
input block and the kernel are transformed (``V = B^T d B``, ``U = G g G^T``), multiplied
position by position and summed over the input channels (36 matrix products
``M_xi = V_xi U_xi``), and transformed back (``Y = A^T M A``). In exact arithmetic the
result is the convolution's; in float32 it differs by rounding (about 1e-5 relative: the
transforms' constants reach 8).

No library we can install does this on an AVX2 CPU: oneDNN's Winograd needs AVX-512,
ONNX Runtime and torch's oneDNN convolutions are direct, and NNPACK (inside torch) ran no
faster than oneDNN on this network (docs/architecture.md, docs/performance-perception.md).

Owns: :mod:`.kernels` (the compiled code: vector intrinsics in generic LLVM IR and the
numba loops around them), :mod:`.net` (the folded network, its slices and threads),
:mod:`.warm` (compiling the loops at install). The backend
covers the networks of the ``default`` preset (:func:`unsupported` names the others): a
patch stem and one stage of basic blocks; the head runs in torch.
"""

from percopt_cli.imaging import cache as _cache

_cache.ensure()  # before .kernels imports numba: a writable cache folder (imaging/cache.py)

__all__ = ["SLICE", "WIDTH_STEP", "unsupported"]

SLICE = 16
"""Images per slice: a slice's transformed inputs and products (1.2 MB each at 32 channels) stay in cache."""

WIDTH_STEP = 16
"""The network's width must be a multiple of this (the products' column strip, :data:`.kernels.COLS`)."""


def unsupported(arch) -> str | None:
    """Why the Winograd network cannot run architecture ``arch``, or None when it can."""
    if arch.stem != "patch" or len(arch.depth) != 1:
        return "winograd runs networks with a patch stem and one stage (the default preset)"
    if arch.width % WIDTH_STEP or (arch.image_size // arch.stem_stride) % 4:
        return f"winograd needs a width divisible by {WIDTH_STEP} and a feature map side divisible by 4"
    return None
