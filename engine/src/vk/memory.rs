//! Named device buffers on gpu-allocator. A [`Buffer`] is a shared handle: recordings and
//! programs hold clones, and the memory goes when the last one drops. Every live buffer is
//! in the context's registry under its name, so teardown can name what leaked.

use std::ops::{Bound, RangeBounds};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};

use super::{Context, Shared};
use crate::error::{Error, Result, VkResultExt};

/// Where a buffer lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MemoryLocation {
    /// Device-local working memory.
    Device,
    /// Host-visible memory written by the host and read by the device (staging uploads).
    Upload,
    /// Host-visible memory written by the device and read by the host (read-back).
    Download,
}

pub(crate) struct BufferInner {
    shared: Arc<Shared>,
    pub(crate) raw: vk::Buffer,
    allocation: Mutex<Option<Allocation>>,
    pub(crate) id: u64,
    pub(crate) size: u64,
    pub(crate) name: String,
    pub(crate) location: MemoryLocation,
}

impl Drop for BufferInner {
    fn drop(&mut self) {
        unsafe {
            if let Ok(mut a) = self.allocation.lock() {
                if let Some(a) = a.take() {
                    if let Ok(mut alloc) = self.shared.allocator.lock() {
                        let _ = alloc.free(a);
                    }
                }
            }
            self.shared.device.destroy_buffer(self.raw, None);
        }
        if let Ok(mut live) = self.shared.live.lock() {
            live.remove(&self.id);
        }
    }
}

/// A named device buffer, or a view of a byte range of one ([`Buffer::view`]). Cloning
/// shares it.
#[derive(Clone)]
pub struct Buffer {
    pub(crate) inner: Arc<BufferInner>,
    /// The view's first byte in the underlying buffer, and its length.
    off: u64,
    len: u64,
}

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Buffer({:?}, {} bytes at {})",
            self.inner.name, self.len, self.off
        )
    }
}

/// A byte range of a buffer, as bound to one kernel binding.
#[derive(Clone, Debug)]
pub struct BufferSlice {
    pub buffer: Buffer,
    pub offset: u64,
    pub size: u64,
}

impl Buffer {
    pub fn name(&self) -> &str {
        &self.inner.name
    }

    /// The view's size in bytes (the whole buffer's for a buffer).
    pub fn size(&self) -> u64 {
        self.len
    }

    /// The bytes of the underlying buffer, which every view of it shares.
    pub(crate) fn allocated(&self) -> u64 {
        self.inner.size
    }

    pub fn location(&self) -> MemoryLocation {
        self.inner.location
    }

    /// The underlying buffer's id, which its views share: hazards are tracked per
    /// underlying buffer.
    pub(crate) fn id(&self) -> u64 {
        self.inner.id
    }

    /// What tells views apart: the underlying buffer, the view's offset and its length.
    pub fn key(&self) -> (u64, u64, u64) {
        (self.inner.id, self.off, self.len)
    }

    /// The view's first byte in the underlying buffer (0 for a buffer).
    pub fn offset(&self) -> u64 {
        self.off
    }

    /// The underlying buffer, whole.
    pub fn root(&self) -> Buffer {
        Buffer {
            inner: self.inner.clone(),
            off: 0,
            len: self.inner.size,
        }
    }

    /// Bytes `offset .. offset + size` of this buffer (or view) as a buffer of its own,
    /// sharing the memory. Kernels bind exactly the view's range, so its offset must meet
    /// the device's binding alignments where it is bound.
    pub fn view(&self, offset: u64, size: u64) -> Result<Buffer> {
        if offset.checked_add(size).is_none_or(|e| e > self.len) {
            return Err(Error::Invalid(format!(
                "view {offset}..+{size} outside buffer `{}` of {} bytes",
                self.inner.name, self.len
            )));
        }
        Ok(Buffer {
            inner: self.inner.clone(),
            off: self.off + offset,
            len: size,
        })
    }

    /// The whole buffer (or view).
    pub fn all(&self) -> BufferSlice {
        BufferSlice {
            buffer: self.root(),
            offset: self.off,
            size: self.len,
        }
    }

    /// A byte range of the buffer (or view); panics only on a range outside it (a
    /// programming error).
    pub fn slice(&self, range: impl RangeBounds<u64>) -> BufferSlice {
        let start = match range.start_bound() {
            Bound::Included(&s) => s,
            Bound::Excluded(&s) => s + 1,
            Bound::Unbounded => 0,
        };
        let end = match range.end_bound() {
            Bound::Included(&e) => e + 1,
            Bound::Excluded(&e) => e,
            Bound::Unbounded => self.len,
        };
        assert!(
            start <= end && end <= self.len,
            "slice {start}..{end} outside buffer `{}` of {} bytes",
            self.inner.name,
            self.len
        );
        BufferSlice {
            buffer: self.root(),
            offset: self.off + start,
            size: end - start,
        }
    }

    /// Writes bytes into a host-visible buffer (Upload or Download location).
    pub fn write_mapped(&self, offset: u64, data: &[u8]) -> Result<()> {
        let a = self
            .inner
            .allocation
            .lock()
            .map_err(|_| Error::Invalid("poisoned".into()))?;
        let slice = a.as_ref().and_then(|a| a.mapped_ptr()).ok_or_else(|| {
            Error::Invalid(format!("buffer `{}` is not host-visible", self.inner.name))
        })?;
        if offset + data.len() as u64 > self.len {
            return Err(Error::Invalid(format!(
                "write of {} bytes at {offset} overflows buffer `{}` of {} bytes",
                data.len(),
                self.inner.name,
                self.len
            )));
        }
        unsafe {
            std::ptr::copy_nonoverlapping(
                data.as_ptr(),
                (slice.as_ptr() as *mut u8).add((self.off + offset) as usize),
                data.len(),
            );
        }
        Ok(())
    }

    /// Reads bytes from a host-visible buffer.
    pub fn read_mapped(&self, offset: u64, len: u64) -> Result<Vec<u8>> {
        let a = self
            .inner
            .allocation
            .lock()
            .map_err(|_| Error::Invalid("poisoned".into()))?;
        let ptr = a.as_ref().and_then(|a| a.mapped_ptr()).ok_or_else(|| {
            Error::Invalid(format!("buffer `{}` is not host-visible", self.inner.name))
        })?;
        if offset + len > self.len {
            return Err(Error::Invalid(format!(
                "read of {len} bytes at {offset} overflows buffer `{}` of {} bytes",
                self.inner.name, self.len
            )));
        }
        let mut out = vec![0u8; len as usize];
        unsafe {
            std::ptr::copy_nonoverlapping(
                (ptr.as_ptr() as *const u8).add((self.off + offset) as usize),
                out.as_mut_ptr(),
                len as usize,
            );
        }
        Ok(out)
    }
}

impl From<&Buffer> for BufferSlice {
    fn from(b: &Buffer) -> Self {
        b.all()
    }
}

impl Context {
    /// Creates a named buffer of `size` bytes (at least 4; rounded up to a multiple of 4
    /// so that fills and u32 views are always valid).
    pub fn buffer(&self, name: &str, size: u64, location: MemoryLocation) -> Result<Buffer> {
        let size = size.max(4).div_ceil(4) * 4;
        let sh = &self.shared;
        if size > sh.info.max_allocation_size {
            return Err(Error::Invalid(format!(
                "buffer `{name}` of {size} bytes exceeds the device's maxMemoryAllocationSize of {} bytes",
                sh.info.max_allocation_size
            )));
        }
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST
            | vk::BufferUsageFlags::INDIRECT_BUFFER
            | vk::BufferUsageFlags::UNIFORM_BUFFER
            | vk::BufferUsageFlags::UNIFORM_TEXEL_BUFFER
            | vk::BufferUsageFlags::STORAGE_TEXEL_BUFFER;
        let ci = vk::BufferCreateInfo::default()
            .size(size)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        unsafe {
            let raw = sh.device.create_buffer(&ci, None).vk("vkCreateBuffer")?;
            let req = sh.device.get_buffer_memory_requirements(raw);
            let loc = match location {
                MemoryLocation::Device => gpu_allocator::MemoryLocation::GpuOnly,
                MemoryLocation::Upload => gpu_allocator::MemoryLocation::CpuToGpu,
                MemoryLocation::Download => gpu_allocator::MemoryLocation::GpuToCpu,
            };
            let alloc = sh
                .allocator
                .lock()
                .map_err(|_| Error::Invalid("allocator lock poisoned".into()))?
                .allocate(&AllocationCreateDesc {
                    name,
                    requirements: req,
                    location: loc,
                    linear: true,
                    allocation_scheme: AllocationScheme::GpuAllocatorManaged,
                });
            let alloc = match alloc {
                Ok(a) => a,
                Err(e) => {
                    sh.device.destroy_buffer(raw, None);
                    let (in_use, count) = sh
                        .live
                        .lock()
                        .map(|l| (l.values().map(|v| v.1).sum(), l.len()))
                        .unwrap_or_default();
                    return Err(Error::Alloc {
                        name: name.into(),
                        size,
                        in_use,
                        count,
                        source: e,
                    });
                }
            };
            if let Err(e) = sh
                .device
                .bind_buffer_memory(raw, alloc.memory(), alloc.offset())
            {
                if let Ok(mut a) = sh.allocator.lock() {
                    let _ = a.free(alloc);
                }
                sh.device.destroy_buffer(raw, None);
                return Err(Error::Vk {
                    call: "vkBindBufferMemory",
                    result: e,
                });
            }
            let id = sh.next_id.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut live) = sh.live.lock() {
                live.insert(id, (name.to_string(), size));
            }
            Ok(Buffer {
                inner: Arc::new(BufferInner {
                    shared: sh.clone(),
                    raw,
                    allocation: Mutex::new(Some(alloc)),
                    id,
                    size,
                    name: name.to_string(),
                    location,
                }),
                off: 0,
                len: size,
            })
        }
    }

    /// A device buffer holding `data`, uploaded through a staging buffer.
    pub fn buffer_from<T: bytemuck::Pod>(&self, name: &str, data: &[T]) -> Result<Buffer> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.buffer(name, bytes.len() as u64, MemoryLocation::Device)?;
        self.upload(&buf, 0, bytes)?;
        Ok(buf)
    }

    /// Copies `data` into `buf` at `offset` through a staging buffer, and waits.
    pub fn upload(&self, buf: &Buffer, offset: u64, data: &[u8]) -> Result<()> {
        if data.is_empty() {
            return Ok(());
        }
        let mut rec = crate::Recording::new();
        rec.write(buf, offset, data);
        let prog = self.build(&rec)?;
        self.run(&prog)
    }

    /// Reads `len` bytes of `buf` from `offset` through a read-back buffer, and waits.
    pub fn download(&self, buf: &Buffer, offset: u64, len: u64) -> Result<Vec<u8>> {
        if len == 0 {
            return Ok(vec![]);
        }
        let mut rec = crate::Recording::new();
        let rb = rec.read_back(&buf.slice(offset..offset + len));
        let prog = self.build(&rec)?;
        self.run(&prog)?;
        prog.read(rb)
    }

    /// [`Context::download`] of a whole buffer as `T`s.
    pub fn download_vec<T: bytemuck::Pod>(&self, buf: &Buffer, count: usize) -> Result<Vec<T>> {
        let bytes = self.download(buf, 0, (count * std::mem::size_of::<T>()) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }
}
