"""A torch port of dlib's face-recognition ResNet (``dlib_face_recognition_resnet_model_v1``).

Why: dlib recognises our grey renders (``ID[dlib]``, :mod:`mi_lego.eval.dlib_id`), but its
C++ network gives no gradients. This module reads the same weights from the installed
``face_recognition_models`` package (CC0; never committed here) into an equivalent torch
network, so the descriptor can be a differentiable identity term. The weights are parsed
from dlib's own serialisation (``.dat``); the architecture is the one of dlib's
``dnn_face_recognition_ex.cpp`` (29 convolutions, affine layers in place of batch norm,
a 128-d ``fc_no_bias`` head); :func:`load_dlib_resnet` checks every layer's stored shape,
stride and padding against it.

Input: float32 (N, 3, 150, 150) RGB face chips in [0, 255] (dlib's ``get_face_chip`` with
size 150, padding 0.25). Output: float32 (N, 128), dlib's descriptor (not normalised;
dlib's usual same-person threshold is a Euclidean distance of 0.6).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import MiLegoError, import_extra

#: dlib ``input_rgb_image``: (pixel - mean) / 256, per channel (R, G, B)
INPUT_MEAN = (122.782, 117.001, 104.298)


class DlibFormatError(MiLegoError, ValueError):
    """The file is not the dlib face-recognition ResNet this port expects."""


class _Reader:
    """dlib's serialisation: packed integers (size|sign byte, then little-endian bytes),
    strings (packed length + bytes) and tensors (version 2, 4 packed dims, raw float32 LE)."""

    def __init__(self, data: bytes, pos: int = 0):
        self.b, self.pos = data, pos

    def int(self) -> int:
        if self.pos >= len(self.b):
            raise DlibFormatError("file ends inside a packed integer")
        head = self.b[self.pos]
        n, neg = head & 0x0F, head & 0x80
        v = int.from_bytes(self.b[self.pos + 1:self.pos + 1 + n], "little")
        self.pos += 1 + n
        return -v if neg else v

    def tensor(self) -> torch.Tensor:
        if self.int() != 2:
            raise DlibFormatError(f"unexpected tensor version at byte {self.pos}")
        dims = [self.int() for _ in range(4)]
        n = dims[0] * dims[1] * dims[2] * dims[3]
        if self.pos + 4 * n > len(self.b):
            raise DlibFormatError("truncated tensor")
        out = np.frombuffer(self.b, dtype="<f4", count=n, offset=self.pos)
        self.pos += 4 * n
        return torch.from_numpy(out.astype(np.float32)).reshape(dims)

    def find(self, tag: bytes) -> None:
        i = self.b.find(bytes([1, len(tag)]) + tag, self.pos)
        if i < 0:
            raise DlibFormatError(f"layer {tag.decode()!r} not found after byte {self.pos}")
        self.pos = i + 2 + len(tag)


class _ConvAffine(nn.Module):
    """dlib ``affine<con<...>>`` (batch norm folded into a per-channel scale and shift)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int):
        super().__init__()
        # dlib's default padding: k // 2 at stride 1, none otherwise
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2 if stride == 1 else 0)
        self.scale = nn.Parameter(torch.ones(cout))
        self.shift = nn.Parameter(torch.zeros(cout))

    def forward(self, x):
        return self.conv(x) * self.scale[:, None, None] + self.shift[:, None, None]


def _add_padded(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """dlib ``add_prev``: tensors of different size are zero-padded to the larger one."""
    shape = [max(s, t) for s, t in zip(a.shape, b.shape)]

    def pad(x):
        return F.pad(x, (0, shape[3] - x.shape[3], 0, shape[2] - x.shape[2], 0, shape[1] - x.shape[1]))
    return pad(a) + pad(b)


class _Residual(nn.Module):
    def __init__(self, cin: int, cout: int, down: bool):
        super().__init__()
        self.down = down
        self.a = _ConvAffine(cin, cout, 3, 2 if down else 1)
        self.b = _ConvAffine(cout, cout, 3, 1)

    def forward(self, x):
        y = self.b(F.relu(self.a(x)))
        short = F.avg_pool2d(x, 2, 2) if self.down else x
        return F.relu(_add_padded(y, short))


#: (channels, down-sampling first block, number of blocks), input to output (alevel4 .. alevel0)
_LEVELS = ((32, False, 3), (64, True, 4), (128, True, 3), (256, True, 3), (256, True, 1))


class DlibResNet(nn.Module):
    """dlib's face-recognition ResNet: (N, 3, 150, 150) RGB chip in [0, 255] -> (N, 128)."""

    def __init__(self):
        super().__init__()
        self.stem = _ConvAffine(3, 32, 7, 2)
        blocks, cin = [], 32
        for cout, down, n in _LEVELS:
            for i in range(n):
                blocks.append(_Residual(cin, cout, down and i == 0))
                cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.fc = nn.Linear(256, 128, bias=False)
        self.register_buffer("mean", torch.tensor(INPUT_MEAN).reshape(1, 3, 1, 1))

    def forward(self, chips: torch.Tensor) -> torch.Tensor:
        x = (chips - self.mean) / 256.0
        x = F.max_pool2d(F.relu(self.stem(x)), 3, 2)
        x = self.blocks(x)
        return self.fc(x.mean(dim=(2, 3)))

    def conv_affines(self) -> list[_ConvAffine]:
        """The convolution + affine pairs in dlib's file order (input to output)."""
        out = [self.stem]
        for blk in self.blocks:
            out += [blk.a, blk.b]
        return out


def default_weights() -> Path:
    """``dlib_face_recognition_resnet_model_v1.dat`` of the installed ``face_recognition_models``."""
    from ..eval.dlib_id import RESNET_FILE, models_dir

    return models_dir() / RESNET_FILE


def load_dlib_resnet(path: str | Path | None = None) -> DlibResNet:
    """Build :class:`DlibResNet` with the weights of dlib's ``.dat`` file (default: the installed one).

    Raises :class:`DlibFormatError` when a layer's stored shape, stride or padding differs from
    the architecture (a different dlib network), and ``DlibUnavailable`` when the package is missing.
    """
    path = Path(path) if path is not None else default_weights()
    if not path.is_file():
        from ..eval.dlib_id import DlibUnavailable
        raise DlibUnavailable(f"dlib weights not found at {path}; pip install 'mi-lego[dlib]' "
                              "(face_recognition_models)")
    r = _Reader(path.read_bytes())
    net = DlibResNet()
    with torch.no_grad():
        for ca in net.conv_affines():
            conv = ca.conv
            cout, cin, k, _ = conv.weight.shape
            r.find(b"con_4")
            params = r.tensor().flatten()
            nf, nr, nc, sy, sx, py, px = (r.int() for _ in range(7))
            want = (cout, k, k, conv.stride[0], conv.stride[1], conv.padding[0], conv.padding[1])
            if (nf, nr, nc, sy, sx, py, px) != want or params.numel() != cout * cin * k * k + cout:
                raise DlibFormatError(f"{path}: convolution {(nf, nr, nc, sy, sx, py, px)} "
                                      f"({params.numel()} values), expected {want}")
            conv.weight.copy_(params[:cout * cin * k * k].reshape(cout, cin, k, k))
            conv.bias.copy_(params[cout * cin * k * k:])
            r.find(b"affine_")
            ab = r.tensor().flatten()
            if ab.numel() != 2 * cout:
                raise DlibFormatError(f"{path}: affine layer of {ab.numel()} values, expected {2 * cout}")
            ca.scale.copy_(ab[:cout])
            ca.shift.copy_(ab[cout:])
        r.find(b"fc_2")
        n_out, n_in = r.int(), r.int()
        w = r.tensor()
        if (n_out, n_in) != (128, 256) or tuple(w.shape[:2]) != (256, 128):
            raise DlibFormatError(f"{path}: fc layer {n_in} -> {n_out}, expected 256 -> 128")
        net.fc.weight.copy_(w.reshape(256, 128).T)
    return net.eval()


def chip_grid(details, height: int, width: int, size: int = 150) -> torch.Tensor:
    """dlib's face-chip sampling map as a ``grid_sample`` grid: float32 (size, size, 2) in [-1, 1].

    ``details``: a ``dlib.chip_details`` (``dlib.get_face_chip_details(shape, size, padding)``)
    for an image of ``height x width`` pixels. dlib's Python API does not expose the chip's
    affine map, so it is read back exactly: dlib's own ``extract_image_chip`` is applied to
    images holding each pixel's x and y coordinate, and an affine map is fitted to the pixels
    that fall inside the image (bilinear interpolation of a linear field is exact).
    """
    dlib = import_extra("dlib", "dlib")

    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cx = np.asarray(dlib.extract_image_chip(np.ascontiguousarray(xx), details), np.float64)
    cy = np.asarray(dlib.extract_image_chip(np.ascontiguousarray(yy), details), np.float64)
    rr, cc = np.mgrid[0:size, 0:size]
    a = np.stack([cc.ravel(), rr.ravel(), np.ones(size * size)], 1)
    b = np.stack([cx.ravel(), cy.ravel()], 1)
    inside = ((cx > 1) & (cy > 1) & (cx < width - 2) & (cy < height - 2)).ravel()
    if inside.sum() < 3 * size:
        raise ValueError("the face chip lies (almost) entirely outside the image")
    sol, *_ = np.linalg.lstsq(a[inside], b[inside], rcond=None)
    xy = torch.tensor(a @ sol, dtype=torch.float32).reshape(size, size, 2)
    # pixel centres -> grid_sample's normalised coordinates (align_corners=False)
    return torch.stack([(xy[..., 0] + 0.5) / width * 2 - 1, (xy[..., 1] + 0.5) / height * 2 - 1], -1)


class DifferentiableDlibID(nn.Module):
    """dlib descriptors of renders with gradients: the alignment is found once, the network is torch.

    ``align(images)`` runs dlib's HOG detector and 5-point landmarks (no gradients) and returns
    one sampling grid per image; ``forward(images, grids)`` resamples the (differentiable)
    renders into 150 px chips with those grids and runs :class:`DlibResNet`. Align on a
    reference render (for example the unstylized face) and reuse its grid for a render of the
    same view to compare the two under one alignment.

    ``images``: float32 (N, H, W, 3) linear radiance. Output: float32 (N, 128).
    """

    def __init__(self, weights: str | Path | None = None, upsample: int = 1):
        super().__init__()
        from ..eval.dlib_id import DlibIdentity

        self.net = load_dlib_resnet(weights)
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._finder = DlibIdentity(upsample=upsample)

    def find_grids(self, images: torch.Tensor) -> list[torch.Tensor | None]:
        """One float32 (150, 150, 2) grid per image of ``images`` (N, H, W, 3); None where no face is found."""
        dlib = import_extra("dlib", "dlib")

        from ..eval.dlib_id import to_uint8_srgb

        out = []
        for im in images.detach().cpu().numpy():
            img = to_uint8_srgb(im)
            shape = self._finder.landmarks(img)
            out.append(None if shape is None else
                       chip_grid(dlib.get_face_chip_details(shape, size=150, padding=0.25), *img.shape[:2]))
        return out

    def align(self, images: torch.Tensor) -> torch.Tensor:
        """float32 (N, 150, 150, 2) grids; raises ``ValueError`` naming the images without a face."""
        grids = self.find_grids(images)
        missing = [i for i, g in enumerate(grids) if g is None]
        if missing:
            raise ValueError(f"dlib found no face in image(s) {missing}; render larger (>= 128 px) "
                             "or frontal views")
        return torch.stack(grids)

    def forward(self, images: torch.Tensor, grids: torch.Tensor) -> torch.Tensor:
        from .colour import linear_to_srgb

        x = linear_to_srgb(images).permute(0, 3, 1, 2) * 255.0
        chips = F.grid_sample(x, grids.to(x), mode="bilinear", padding_mode="zeros", align_corners=False)
        return self.net(chips)
