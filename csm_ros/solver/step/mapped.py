"""Host memory that the step's kernels read and write directly (no copy operation per step).

Small per-step inputs written by the host (the colliders' pose samples) and small per-step
outputs read by it (the step mirror's rows, the colliders' wrench rows) pass between host and device without a copy:
on the CPU the host array is the kernel's array; on a CUDA device the array is pinned host
memory (``cudaMallocHost``), which with unified virtual addressing the device reads and writes
through the same address, so a kernel of the captured step touches it where a copy node would
have stood. Whether the driver maps it is asked once per device (``cuPointerGetAttribute``, the
device pointer of the host pointer); where it does not (or the driver cannot be asked), the
device gets an array of its own and `HostMapped.upload` / `HostMapped.download` copy
asynchronously, as a copy node would.

A device load from host memory crosses the bus (about a microsecond on an H200 host), so a
kernel that reads host-written rows in dependent steps first copies them into device memory
in one parallel pass (every load in flight at once: `kernels.colliders.collider_motion`); writes
are posted and cost the writing kernel nothing to wait for.

Slots: the host writes (or reads) slot ``k % slots`` for step k and the device the slot its
step counter names, so the host must never run more than ``slots - 1`` steps ahead of the
device (the step mirror's throttle keeps it within `mirror.MAX_LEAD`). A kernel's writes are
visible to the host once the host saw the step complete (its mirror row's event).
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np
import warp as wp

#: CUdevice_pointer_attribute CU_POINTER_ATTRIBUTE_DEVICE_POINTER
_DEVICE_POINTER = 3
_mapped_devices: dict = {}


def host_memory_mapped(device) -> bool:
    """Whether kernels on CUDA `device` read pinned host memory through its host address."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return False
    if d.alias not in _mapped_devices:
        probe = wp.zeros(4, dtype=wp.float64, device="cpu", pinned=True)
        try:
            cuda = ctypes.CDLL("libcuda.so.1")
            out = ctypes.c_uint64(0)
            with wp.ScopedDevice(d):  # (its context current on this thread)
                status = cuda.cuPointerGetAttribute(ctypes.byref(out), ctypes.c_int(_DEVICE_POINTER),
                                                    ctypes.c_uint64(probe.ptr))
            mapped = status == 0 and out.value == probe.ptr
        except (OSError, AttributeError):
            mapped = False
        _mapped_devices[d.alias] = mapped
    return _mapped_devices[d.alias]


class HostMapped:
    """An array of `shape` (dtype) written or read by the host through `view` and by the
    device's kernels through `device_array` (see the module docstring); where it holds rows of
    several steps, its first axis is the step's slot.

    Attributes:
        host_array: the Warp array of the host memory (pinned on CUDA).
        device_array: the Warp array the kernels take.
        mapped: whether `device_array` is the host memory itself (no copy in `upload` and
            `download`).
    """

    def __init__(self, shape, dtype, device):
        d = wp.get_device(device)
        shape = (int(shape),) if np.isscalar(shape) else tuple(int(s) for s in shape)
        self.host_array = wp.zeros(shape, dtype=dtype, device="cpu", pinned=d.is_cuda)
        if not d.is_cuda:
            self.device_array, self.mapped = self.host_array, True
        elif host_memory_mapped(d):
            self.device_array = wp.array(ptr=self.host_array.ptr, dtype=dtype, shape=shape, device=d)
            self.mapped = True
        else:
            self.device_array, self.mapped = wp.zeros(shape, dtype=dtype, device=d), False
        self._row = int(np.prod(shape[1:]))

    @functools.cached_property
    def view(self) -> np.ndarray:
        """NumPy array over the host memory (made at its first use, then kept)."""
        return self.host_array.numpy()

    def download(self) -> None:
        """Make the device's writes visible to the host once the step's work completed (a copy
        of the whole array only where the memory is not mapped; asynchronous, inside the
        captured step)."""
        if not self.mapped:
            wp.copy(self.host_array, self.device_array)

    def upload(self, slot: int) -> None:
        """Make the host's writes to slot `slot` (of the first axis, modulo its length) visible
        to the device's next operations (a copy only where the memory is not mapped;
        asynchronous)."""
        if self.mapped:
            return
        k = int(slot) % self.host_array.shape[0]
        wp.copy(self.device_array, self.host_array, dest_offset=k * self._row, src_offset=k * self._row,
                count=self._row)
