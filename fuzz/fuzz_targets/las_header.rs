//! Fuzzes the LAS header + VLR parser and record-layout checks: any bytes give Ok or Err.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ppsurf_stream::io::las::parse_header_bytes(data);
});
