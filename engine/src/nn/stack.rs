//! A batch's per-image tensors laid out side by side. While a graph stacks
//! ([`Graph::stack_begin`]), the k-th tensor of a name that image i allocates is part i of
//! one buffer holding that tensor for every image, so the same activation of all images
//! forms one block that a single dispatch can read ([`Graph::stacked`]): a layer's
//! weight gradient becomes one GEMM over the batch's rows instead of one per image. Each
//! image still records its own ops on its own part; parts are views
//! ([`crate::vk::Buffer::view`]) at offsets aligned for any binding. A part whose size
//! does not meet that alignment is followed by whole rows of padding, zeroed when the
//! block is made and bound by no kernel, so the block still reads as rows: padding adds
//! nothing to a sum over rows.

use std::collections::{HashMap, HashSet};

use super::{DType, Graph, Tensor};
use crate::error::{Error, Result};
use crate::vk::MemoryLocation;

pub(super) struct Stack {
    batch: usize,
    image: usize,
    /// Elements a part's offset must be a multiple of.
    align: usize,
    /// Per name and occurrence within an image: the buffer, one part's elements (its
    /// stride) and shape.
    blocks: HashMap<(String, usize), (crate::vk::Buffer, usize, Vec<usize>)>,
    /// How many tensors of each name each image has allocated: an image may record in
    /// several stretches (a lockstep step's stages), its occurrences count on.
    seen: HashMap<(usize, String), usize>,
    /// While set, new tensors get buffers of their own (a stage recorded once for the
    /// whole batch).
    held: bool,
}

/// The buffers of blocks whose parts are followed by zero rows ([`Graph::stacked`]).
pub(super) type Padded = HashSet<u64>;

impl Graph<'_> {
    /// Starts laying out the next per-image tensors as parts of batch-wide buffers, for
    /// `batch` images; image 0 first ([`Self::stack_image`]).
    pub fn stack_begin(&mut self, batch: usize) -> Result<()> {
        if batch == 0 {
            return Err(Error::Invalid(
                "stacked tensors: a batch of 0 images".into(),
            ));
        }
        *self.stack.borrow_mut() = Some(Stack {
            batch,
            image: 0,
            align: self.part_alignment(),
            blocks: HashMap::new(),
            seen: HashMap::new(),
            held: false,
        });
        Ok(())
    }

    /// Floats a stacked part's offset is a multiple of: the device's storage and texel
    /// buffer offset alignments, so that any kernel may bind a part.
    pub fn part_alignment(&self) -> usize {
        let info = self.ctx.info();
        let bytes = info
            .min_storage_offset_alignment
            .max(info.min_texel_offset_alignment);
        (bytes / 4).max(1) as usize
    }

    /// The image whose tensors are allocated next.
    pub fn stack_image(&mut self, image: usize) -> Result<()> {
        let mut st = self.stack.borrow_mut();
        let st = st.as_mut().ok_or_else(|| {
            Error::Invalid("stacked tensors: stack_image before stack_begin".into())
        })?;
        if image >= st.batch {
            return Err(Error::Invalid(format!(
                "stacked tensors: image {image} of a batch of {}",
                st.batch
            )));
        }
        st.image = image;
        Ok(())
    }

    /// While `held`, new tensors are not parts of blocks (a batch-wide stage between
    /// per-image ones); the images' occurrence counts are kept.
    pub fn stack_hold(&mut self, held: bool) {
        if let Some(st) = self.stack.borrow_mut().as_mut() {
            st.held = held;
        }
    }

    /// Back to one buffer per tensor.
    pub fn stack_end(&mut self) {
        *self.stack.borrow_mut() = None;
    }

    /// The current image's part of `name`'s next block, None when not stacking. A tensor
    /// whose shape differs from its block's (images recording different ops) gets a
    /// buffer of its own.
    pub(super) fn stacked_part(&self, name: &str, shape: &[usize]) -> Result<Option<Tensor>> {
        let mut st = self.stack.borrow_mut();
        let Some(st) = st.as_mut().filter(|st| !st.held) else {
            return Ok(None);
        };
        let n: usize = shape.iter().product();
        let occ = st.seen.entry((st.image, name.to_string())).or_insert(0);
        let key = (name.to_string(), *occ);
        *occ += 1;
        let block = match st.blocks.get(&key) {
            Some(b) => b.clone(),
            None => {
                // Whole rows of `cols`: a multiple of the alignment in rows, so that
                // tensors of as many rows are padded alike (a layer's input and output
                // gradient line up row for row), except one aligned row.
                let cols = shape.last().copied().unwrap_or(1).max(1);
                let rows = n / cols;
                let aligned =
                    rows.is_multiple_of(st.align) || (rows == 1 && cols.is_multiple_of(st.align));
                let stride = match aligned {
                    true => n,
                    false => rows.div_ceil(st.align) * st.align * cols,
                }
                .max(st.align);
                let buf = self.ctx.buffer(
                    name,
                    (stride * st.batch * 4) as u64,
                    MemoryLocation::Device,
                )?;
                if stride != n {
                    // Zeroed once, now: no kernel binds the padding, so it stays zero in
                    // every run of the program.
                    let zeros = vec![0u8; stride * st.batch * 4];
                    self.ctx.upload(&buf, 0, &zeros)?;
                    self.padded.borrow_mut().insert(buf.key().0);
                }
                let b = (buf, stride, shape.to_vec());
                st.blocks.insert(key, b.clone());
                b
            }
        };
        let (buf, stride, block_shape) = block;
        if block_shape != shape {
            return Ok(None);
        }
        Ok(Some(Tensor {
            name: name.to_string(),
            buf: buf.view((st.image * stride * 4) as u64, (n * 4) as u64)?,
            shape: shape.to_vec(),
            dtype: DType::F32,
        }))
    }

    /// The parts as one tensor [Σ rows, cols] when they are equally long f32 parts of one
    /// buffer, in order, each of whole rows of `cols`, and either back to back or apart
    /// by zero rows only (a padded block's); None otherwise.
    pub fn stacked(&self, parts: &[&Tensor], cols: usize) -> Option<Tensor> {
        let first = parts.first()?;
        let len = first.buf.size();
        if cols == 0 || first.numel() % cols != 0 || len != first.numel() as u64 * 4 {
            return None;
        }
        let (root, off0) = (first.buf.key().0, first.buf.offset());
        let step = match parts.get(1) {
            Some(p) if p.buf.offset() > off0 => p.buf.offset() - off0,
            Some(_) => return None,
            None => len,
        };
        let padded = step != len;
        if padded && (!self.padded.borrow().contains(&root) || step % (cols as u64 * 4) != 0) {
            return None;
        }
        let tiles = parts.iter().enumerate().all(|(i, p)| {
            p.dtype == DType::F32
                && p.buf.key() == (root, off0 + i as u64 * step, len)
                && p.numel() == first.numel()
        });
        if !tiles {
            return None;
        }
        // The last part's padding is not needed.
        let bytes = step * (parts.len() as u64 - 1) + len;
        let buf = first.buf.root().view(off0, bytes).ok()?;
        Some(Tensor {
            name: first.name.clone(),
            buf,
            shape: vec![bytes as usize / 4 / cols, cols],
            dtype: DType::F32,
        })
    }
}
