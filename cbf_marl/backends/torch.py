"""The torch back end (``compute="torch"``): the shield's rows and exact projection on tensors.

:class:`TorchBackend` runs :meth:`dense_rows`, :meth:`sensed_rows`, :meth:`project`,
:meth:`obstacle_rows` and :meth:`nearest_distance` through :mod:`cbf_marl.torch` (the
library's formulas re-bound to torch, on ``device``); the rest of the protocol (the least
violation and the fallbacks of robots without a solution, the engine's physics and statistics)
is the numpy back end's, which it extends. Every method takes and returns numpy arrays, as the
protocol says, so the shield, the env and every client use it as they use the others; code that
holds tensors already (VMAS, a training loop on a GPU) calls :mod:`cbf_marl.torch` directly and
never leaves the device.
"""

from __future__ import annotations

import numpy as np

from cbf_marl.backends.numpy import NumpyBackend


class TorchBackend(NumpyBackend):
    """:class:`~cbf_marl.backends.numpy.NumpyBackend` with its rows and projection on torch.

    Args:
        device: where the tensors live (``"cpu"``, ``"cuda"``, ...).
        dtype: ``"float64"`` (default: agrees with numpy to round-off) or ``"float32"``.
    """

    name = "torch"

    def __init__(self, device: str = "cpu", dtype: str = "float64"):
        import torch

        super().__init__()
        self.device, self.dtype = torch.device(device), getattr(torch, dtype)

    def __reduce__(self):
        return (TorchBackend, (str(self.device), str(self.dtype).removeprefix("torch.")))

    def _in(self, *arrays):
        import torch

        return [torch.as_tensor(np.ascontiguousarray(x), device=self.device) for x in arrays]

    @staticmethod
    def _out(*tensors):
        return [t.detach().cpu().numpy() for t in tensors]

    def _float(self, *arrays):
        return [t.to(self.dtype) for t in self._in(*arrays)]

    def dense_rows(self, positions, velocities, mask, scheme, params):
        from cbf_marl import torch as ct

        p, v = self._float(positions, velocities)
        (m,) = self._in(mask)
        p_rel = p[..., None, :, :] - p[..., :, None, :]
        v_rel = v[..., None, :, :] - v[..., :, None, :]
        coincident = m & (ct.F.distance(p_rel[..., 0], p_rel[..., 1]) < ct._formulas.COINCIDENT)
        a, b = ct.sensed_rows(p_rel, v_rel, v, m & ~coincident, scheme.name, params)
        return (*self._out(a, b), coincident.cpu().numpy())

    def sensed_rows(self, p_rel, v_rel, v_self, mask, scheme, params):
        from cbf_marl import torch as ct

        p, v, s = self._float(p_rel, v_rel, v_self)
        (m,) = self._in(mask)
        return tuple(self._out(*ct.sensed_rows(p, v, s, m, scheme.name, params)))

    def project(self, u0, a, b, mask, scale):
        from cbf_marl import torch as ct

        u, a_t, b_t = self._float(u0, a, b)
        (m,) = self._in(mask)
        if scale != 1.0:
            a_t, b_t = a_t / scale, b_t / scale
        x, found = ct.project(u, a_t, b_t, m)
        return x.detach().cpu().numpy().astype(np.float64), found.cpu().numpy(), None

    def nearest_distance(self, positions):
        import torch

        from cbf_marl import torch as ct

        (p,) = self._float(positions)
        p_rel = p[..., None, :, :] - p[..., :, None, :]
        d = ct.F.distance(p_rel[..., 0], p_rel[..., 1])
        eye = torch.eye(p.shape[-2], dtype=torch.bool, device=d.device)
        return torch.where(eye, torch.full_like(d, float("inf")), d).amin(dim=-1).cpu().numpy().astype(np.float64)

    def obstacle_rows(self, positions, velocities, circles, segments, box, params, r_o):
        from cbf_marl import torch as ct

        p, v = self._float(positions, velocities)
        return tuple(self._out(*ct.obstacle_rows(p, v, circles, segments, box, params, r_o)))
