//! The only `unsafe` code in the crate: read-only memory maps of byte windows of a file.
//!
//! Readers map one window at a time (a chunk of records), decode it and drop the map, so mapped
//! file pages never accumulate in RSS (DESIGN.md §3.3). The remaining risk of any memory map is a
//! file that another process truncates while it is mapped: touching a page past the new end
//! raises SIGBUS. We reduce the window to a few MiB and re-check the file length right before each
//! mapping, so the race is confined to the microseconds between that check and the decode of
//! one window; a file that shrinks between windows is reported as truncated, not crashed on.

use std::fs::File;

use memmap2::{Advice, Mmap, MmapOptions};

/// A read-only mapped window `[offset, offset + len)` of a file.
pub struct Window {
    map: Option<Mmap>,
    /// Bytes between the page-aligned map start and the requested offset.
    lead: usize,
    len: usize,
}

impl Window {
    /// Maps `len` bytes at `offset`. Returns `Ok(None)` when the file is now shorter than
    /// `offset + len` (it shrank), so the caller can report truncation.
    pub fn map(file: &File, offset: u64, len: usize) -> std::io::Result<Option<Window>> {
        let file_len = file.metadata()?.len();
        if offset.checked_add(len as u64).is_none_or(|end| end > file_len) {
            return Ok(None);
        }
        if len == 0 {
            return Ok(Some(Window { map: None, lead: 0, len: 0 }));
        }
        const PAGE: u64 = 4096;
        let aligned = offset - offset % PAGE;
        let lead = (offset - aligned) as usize;
        // SAFETY: the map is read-only and private to this struct; we checked just above that the
        // file covers the whole window. A concurrent truncation by another process is the
        // documented residual risk of this module (see the module docs).
        #[allow(unsafe_code)]
        let map = unsafe { MmapOptions::new().offset(aligned).len(lead + len).populate().map(file)? };
        // MAP_POPULATE faults the window in with one call (page faults dominated the decode
        // time otherwise); the advice is a hint only, failure to apply it is harmless.
        let _ = map.advise(Advice::Sequential);
        Ok(Some(Window { map: Some(map), lead, len }))
    }

    /// The requested bytes.
    pub fn bytes(&self) -> &[u8] {
        match &self.map {
            Some(m) => &m[self.lead..self.lead + self.len],
            None => &[],
        }
    }
}
