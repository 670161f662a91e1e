//! CPU twin of kernel `bandwidth`: the words `dst` holds after a move in each pattern.

use crate::ops::bandwidth::Pattern;

/// `dst` after moving `src` in `pattern` through `idx` (a permutation of 0..src.len() for
/// gather and scatter; ignored by the copies).
pub fn move_words(pattern: Pattern, src: &[u32], idx: &[u32]) -> Vec<u32> {
    match pattern {
        Pattern::Copy | Pattern::U64 | Pattern::Vec4 | Pattern::Vec4Loop => src.to_vec(),
        Pattern::Gather => idx.iter().map(|&j| src[j as usize]).collect(),
        Pattern::Scatter => {
            let mut dst = vec![0; src.len()];
            for (i, &j) in idx.iter().enumerate() {
                dst[j as usize] = src[i];
            }
            dst
        }
    }
}
