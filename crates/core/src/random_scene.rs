//! Random "6K box" scenes (CCONV_SPEC §4.4).
