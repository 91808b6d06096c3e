//! Run-time choice of the instruction set for the hot loops.

/// Runs `$body` compiled for the best instruction set this CPU has (AVX-512 or
/// AVX2 + FMA on x86-64, chosen at run time), else for the baseline. The body is
/// an `#[inline(always)]` call, so each variant is the same loops vectorised
/// wider. Rust never contracts `a * b + c` into an FMA, and `mul_add` is the
/// correctly rounded FMA everywhere, so every variant gives bit-identical results.
macro_rules! dispatch {
    // The tiers, for `$name` with the generic parameters `$gen` (none, or
    // `<G: Bound>`: the body's own parameter is inferred from the arguments).
    (@tiers $name:ident [$($gen:tt)*] ($($arg:ident: $ty:ty),*) => $body:path) => {
        #[allow(clippy::too_many_arguments)]
        fn $name $($gen)* ($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide512 $($gen)* ($($arg: $ty),*) { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide256 $($gen)* ($($arg: $ty),*) { $body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                {
                    // SAFETY: the CPU reports AVX-512F/VL/BW, the only features
                    // `wide512` is compiled to use.
                    return unsafe { wide512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU reports AVX2, the only feature `wide256` uses.
                    return unsafe { wide256($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
    // Generic over one type `$g` (a filter basis).
    ($name:ident<$g:ident: $bound:path>($($arg:ident: $ty:ty),*) => $body:path) => {
        dispatch!(@tiers $name [<$g: $bound>] ($($arg: $ty),*) => $body);
    };
    ($name:ident($($arg:ident: $ty:ty),*) => $body:path) => {
        dispatch!(@tiers $name [] ($($arg: $ty),*) => $body);
    };
    // `$name` runs `$bf16_body` on CPUs that also have AVX512-BF16 and otherwise
    // `$portable`, the tiers above over `$body` (defined here too).
    ($name:ident($($arg:ident: $ty:ty),*) => avx512bf16: $bf16_body:path, else $portable:ident: $body:path) => {
        dispatch!($portable($($arg: $ty),*) => $body);
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512bf16")]
                unsafe fn bf16_512($($arg: $ty),*) { $bf16_body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512bf16")
                {
                    // SAFETY: the CPU reports AVX-512F/VL/BW and AVX512-BF16, the
                    // only features `bf16_512` is compiled to use.
                    return unsafe { bf16_512($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
}
