//! Fuzzes the PLY header parser: any bytes give Ok or Err.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(h) = ppsurf_stream::io::ply::parse_header(data) {
        assert!(h.header_len <= data.len());
    }
});
