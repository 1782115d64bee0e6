//! f32 to bf16: rounding (bf16 products) and splitting into two bf16 parts
//! (f32 products on the tile unit, see `amx.rs`), one value or whole rows.

/// x rounded to bf16 (nearest, ties to even), as the high half of a u32.
#[inline(always)]
pub(crate) fn round(x: f32) -> u32 {
    let b = x.to_bits();
    b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000
}

/// The two bf16 parts of x (as the high halves of f32 bit patterns):
/// hi = x rounded to bf16 (nearest, ties to even), lo = (x − hi) rounded.
/// (|x| above bf16's largest finite value, ~3.39e38, rounds to infinity; the
/// model's operands are many orders of magnitude below that.)
#[inline(always)]
pub(crate) fn split(x: f32) -> (u32, u32) {
    #[inline(always)]
    fn round(x: f32) -> u32 {
        let b = x.to_bits();
        b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000
    }
    let hi = round(x);
    (hi, round(x - f32::from_bits(hi)))
}

multiversion! {
    /// A row split into bf16 parts for the tile unit (see [`split`]).
    pub(crate) fn split_row(x: &[f32], hi: &mut [u16], lo: &mut [u16]) {
        for ((&v, h), l) in x.iter().zip(hi).zip(lo) {
            let (a, b) = split(v);
            *h = (a >> 16) as u16;
            *l = (b >> 16) as u16;
        }
    }
}

multiversion! {
    /// Two rows split into bf16 parts and interleaved into the tile unit's pair
    /// layout: `even`'s part in the low half, `odd`'s in the high half.
    pub(crate) fn split_pair_row(even: &[f32], odd: &[f32], hi: &mut [u32], lo: &mut [u32]) {
        for (((&e, &o), h), l) in even.iter().zip(odd).zip(hi).zip(lo) {
            let (eh, el) = split(e);
            let (oh, ol) = split(o);
            *h = (eh >> 16) | oh;
            *l = (el >> 16) | ol;
        }
    }
}

multiversion! {
    /// A row rounded to bf16 (see [`round`]).
    pub(crate) fn bf16_row(x: &[f32], out: &mut [u16]) {
        for (&v, o) in x.iter().zip(out) {
            *o = (round(v) >> 16) as u16;
        }
    }
}

multiversion! {
    /// Two rows rounded to bf16 and interleaved into the pair layout (`even`'s
    /// value in the low half, `odd`'s in the high half), in panels of 32
    /// columns: column c goes to `out[(c / 32)·panel + c % 32]`.
    pub(crate) fn bf16_pair_row_panels(even: &[f32], odd: &[f32], out: &mut [u32], panel: usize) {
        for (j, (e, o)) in even.chunks(32).zip(odd.chunks(32)).enumerate() {
            let d = &mut out[j * panel..j * panel + e.len()];
            for ((&e, &o), d) in e.iter().zip(o).zip(d) {
                *d = (round(e) >> 16) | round(o);
            }
        }
    }
}
