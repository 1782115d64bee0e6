//! Strided matrix views and f32 products on them (gemm's kernels, one thread).

/// A strided matrix view (element (r, c) at `ptr + r·rs + c·cs`), borrowing the
/// memory it points into for `'a`. Its fields are private so that a view's
/// bounds, checked where it is made ([`RawMat::of`]) or promised by the caller
/// ([`RawMat::raw`]), cannot be changed afterwards: read them through the
/// accessors.
#[derive(Clone, Copy)]
pub(crate) struct RawMat<'a> {
    ptr: *const f32,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
    _borrow: std::marker::PhantomData<&'a [f32]>,
}

impl<'a> RawMat<'a> {
    #[inline(always)]
    pub(crate) fn ptr(&self) -> *const f32 {
        self.ptr
    }
    #[inline(always)]
    pub(crate) fn rows(&self) -> usize {
        self.rows
    }
    #[inline(always)]
    pub(crate) fn cols(&self) -> usize {
        self.cols
    }
    /// Row stride.
    #[inline(always)]
    pub(crate) fn rs(&self) -> usize {
        self.rs
    }
    /// Column stride.
    #[inline(always)]
    pub(crate) fn cs(&self) -> usize {
        self.cs
    }

    /// Row-major view of `rows × cols` with row stride `rs`, starting at `s[offset]`.
    pub(crate) fn of(
        s: &'a [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        rs: usize,
    ) -> RawMat<'a> {
        let m = RawMat {
            ptr: s[offset..].as_ptr(),
            rows,
            cols,
            rs,
            cs: 1,
            _borrow: std::marker::PhantomData,
        };
        assert!(offset + m.span() <= s.len(), "matrix view out of bounds");
        m
    }

    /// Row-major view over raw memory (rows may overlap other threads' columns).
    ///
    /// # Safety
    /// `ptr` must stay readable over the view's span while the view is used.
    pub(crate) unsafe fn raw(ptr: *const f32, rows: usize, cols: usize, rs: usize) -> RawMat<'a> {
        RawMat {
            ptr,
            rows,
            cols,
            rs,
            cs: 1,
            _borrow: std::marker::PhantomData,
        }
    }

    pub(crate) fn t(self) -> RawMat<'a> {
        RawMat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    fn span(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// dst (rows × cols, row stride `dst_rs`) = [dst +] a·b, single-threaded.
///
/// # Safety
/// `a` and `b` must point to readable memory covering their spans, `dst` to
/// `(a.rows − 1)·dst_rs + b.cols` writable values that nothing else accesses
/// during the call, and `dst_rs ≥ b.cols`.
pub(crate) unsafe fn gemm_raw(
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: RawMat,
    b: RawMat,
) {
    assert_eq!(a.cols, b.rows, "matmul inner dimensions");
    assert!(dst_rs >= b.cols);
    if a.rows == 0 || b.cols == 0 {
        return;
    }
    gemm::gemm(
        a.rows,
        b.cols,
        a.cols,
        dst,
        1,
        dst_rs as isize,
        accumulate,
        a.ptr,
        a.cs as isize,
        a.rs as isize,
        b.ptr,
        b.cs as isize,
        b.rs as isize,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}
