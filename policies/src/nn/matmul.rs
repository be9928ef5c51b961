//! Matrix products through OpenBLAS's `cblas_sgemm` (Debian's libopenblas, installed by `just
//! setup`), with a backward pass made of the same products.
//!
//! Why not candle's CPU matmul: the `gemm` crate behind it ran Tenma's paper-size linear layers
//! ([2048, 384] x [384, 1536]) at ~35 GFLOP/s on the project's 2-core VM with one thread or two,
//! where OpenBLAS ran ~80 with one and 90-140 with two (`tenma bench policy` prints both, side by
//! side). At paper size the GEMMs were 72% of `act`.
//!
//! Threads: every sgemm call is single-threaded (OpenBLAS's own pool is set to one thread) and
//! the op splits a product into independent tasks (batch entries, or row blocks of one big
//! product) that rayon runs, so nested in the trainer's one-shard-per-core passes it does not
//! oversubscribe the cores. The split depends only on the shapes and the pool size, and each
//! output row is one sgemm's, so results do not depend on thread timing.

use std::ffi::c_int;
use std::sync::Once;

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::ops::leading_offsets;

#[link(name = "openblas")]
unsafe extern "C" {
    fn cblas_sgemm(
        layout: c_int,
        trans_a: c_int,
        trans_b: c_int,
        m: c_int,
        n: c_int,
        k: c_int,
        alpha: f32,
        a: *const f32,
        lda: c_int,
        b: *const f32,
        ldb: c_int,
        beta: f32,
        c: *mut f32,
        ldc: c_int,
    );
    fn openblas_set_num_threads(threads: c_int);
}

// cblas.h's enum values.
const ROW_MAJOR: c_int = 101;
const NO_TRANS: c_int = 111;
const TRANS: c_int = 112;

/// Below this many multiply-adds a product runs as one task: splitting costs more than it gains.
const SPLIT_MIN_MACS: usize = 1 << 18;

/// `a` [..., m, k] times `b` [..., k, n]: the same leading dimensions, or a 2-D `b` shared by
/// every leading index of `a`. f32 CPU tensors go to sgemm; other dtypes and devices to candle.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !super::ops::fused_cpu(&[a, b]) {
        return a.broadcast_matmul(b);
    }
    if b.rank() == 2 && a.rank() > 2 {
        // One [rows, k] x [k, n] product instead of one per leading index.
        let dims = a.dims();
        let (lead, mk) = dims.split_at(dims.len() - 2);
        let rows = lead.iter().product::<usize>() * mk[0];
        let y = matmul(&a.reshape((rows, mk[1]))?, b)?;
        let mut out = dims[..dims.len() - 1].to_vec();
        out.push(b.dim(1)?);
        return y.reshape(out);
    }
    blas_ready(a)?.apply_op2(&blas_ready(b)?, MatMul)
}

/// `t` itself if its last two dimensions are row- or column-major, else a contiguous copy.
fn blas_ready(t: &Tensor) -> Result<Tensor> {
    let l = t.layout();
    let dims = l.dims();
    let r = dims.len();
    if r < 2 {
        candle_core::bail!("matmul: operands need at least two dimensions, got {:?}", dims);
    }
    let s = l.stride();
    match Operand::of(dims[r - 2], dims[r - 1], s[r - 2], s[r - 1]) {
        Some(_) => Ok(t.clone()),
        None => t.contiguous(),
    }
}

/// How sgemm reads one [rows, cols] matrix: as stored, or transposed, with a leading dimension.
#[derive(Debug, Clone, Copy)]
struct Operand {
    trans: c_int,
    ld: usize,
}

impl Operand {
    /// Element (i, j) lives at `i * row_stride + j * col_stride`.
    fn of(rows: usize, cols: usize, row_stride: usize, col_stride: usize) -> Option<Operand> {
        // A dimension of size 1 has no meaningful stride: any leading dimension reads it.
        let row_major =
            (col_stride == 1 || cols == 1).then_some(if rows == 1 { cols } else { row_stride });
        if let Some(ld) = row_major.filter(|&ld| ld >= cols.max(1)) {
            return Some(Operand { trans: NO_TRANS, ld });
        }
        let col_major =
            (row_stride == 1 || rows == 1).then_some(if cols == 1 { rows } else { col_stride });
        col_major.filter(|&ld| ld >= rows.max(1)).map(|ld| Operand { trans: TRANS, ld })
    }
}

fn f32_storage(s: &CpuStorage) -> Result<&[f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => candle_core::bail!("matmul: only f32 on the CPU"),
    }
}

/// One sgemm: `rows` rows of one batch entry's output, with the offsets of its first row of A,
/// its B and its first output row.
struct Task {
    a: usize,
    b: usize,
    c: usize,
    rows: usize,
}

/// The output's base pointer, shared by tasks that write disjoint rows.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: every task writes its own rows of the output and nothing else.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

struct MatMul;

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "policies-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (f32_storage(s1)?, f32_storage(s2)?);
        let (da, db) = (l1.dims(), l2.dims());
        let r = da.len();
        if r < 2 || db.len() != r || da[..r - 2] != db[..r - 2] || da[r - 1] != db[r - 2] {
            candle_core::bail!("matmul: shapes {:?} and {:?} do not multiply", da, db);
        }
        let (m, k, n) = (da[r - 2], da[r - 1], db[r - 1]);
        let mut out_dims = da[..r - 1].to_vec();
        out_dims.push(n);
        let batches = da[..r - 2].iter().product::<usize>();
        let mut dst = vec![0f32; batches * m * n];
        if m * n * k == 0 {
            return Ok((CpuStorage::F32(dst), out_dims.into()));
        }
        let (sa, sb) = (l1.stride(), l2.stride());
        let not_ready =
            || candle_core::Error::Msg("matmul: operand is neither row- nor column-major".into());
        let opa = Operand::of(m, k, sa[r - 2], sa[r - 1]).ok_or_else(not_ready)?;
        let opb = Operand::of(k, n, sb[r - 2], sb[r - 1]).ok_or_else(not_ready)?;
        // Row i of A starts at i * row_step (its stride as stored, whichever way sgemm reads it).
        let row_step = if opa.trans == NO_TRANS { opa.ld } else { 1 };

        let threads = rayon::current_num_threads();
        let split =
            if batches < threads && m * n * k >= SPLIT_MIN_MACS { threads.min(m) } else { 1 };
        let block = m.div_ceil(split);
        let tasks: Vec<Task> = leading_offsets(l1, 2)
            .into_iter()
            .zip(leading_offsets(l2, 2))
            .enumerate()
            .flat_map(|(i, (oa, ob))| {
                (0..m).step_by(block).map(move |r0| Task {
                    a: oa + r0 * row_step,
                    b: ob,
                    c: i * m * n + r0 * n,
                    rows: block.min(m - r0),
                })
            })
            .collect();
        once_single_threaded();
        let out = Out(dst.as_mut_ptr());
        let run = |t: &Task| {
            // Rebinding makes the closure capture the whole `Out` (Sync) rather than its raw
            // pointer field alone (not Sync), which edition 2021's field captures would do.
            #[allow(clippy::redundant_locals)]
            let out = out;
            // SAFETY: the operand descriptions were checked against the layouts above, so sgemm
            // reads inside `a` and `b`; task t writes rows of `dst` no other task writes.
            unsafe {
                cblas_sgemm(
                    ROW_MAJOR,
                    opa.trans,
                    opb.trans,
                    t.rows as c_int,
                    n as c_int,
                    k as c_int,
                    1.0,
                    a.as_ptr().add(t.a),
                    opa.ld as c_int,
                    b.as_ptr().add(t.b),
                    opb.ld as c_int,
                    0.0,
                    out.0.add(t.c),
                    n as c_int,
                )
            }
        };
        if tasks.len() == 1 || batches * m * n * k < SPLIT_MIN_MACS {
            tasks.iter().for_each(run);
        } else {
            tasks.par_iter().for_each(run);
        }
        Ok((CpuStorage::F32(dst), out_dims.into()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let r = a.rank();
        // d(AB)/dA = G B^T, d(AB)/dB = A^T G: transposed views, which sgemm reads in place.
        let ga = matmul(grad, &b.transpose(r - 2, r - 1)?)?;
        let gb = matmul(&a.transpose(r - 2, r - 1)?, grad)?;
        Ok((Some(ga), Some(gb)))
    }
}

/// OpenBLAS starts a pool of one thread per core; this op parallelises itself instead.
fn once_single_threaded() {
    static ONCE: Once = Once::new();
    // SAFETY: sets a process-wide thread count; no argument is a pointer.
    ONCE.call_once(|| unsafe { openblas_set_num_threads(1) });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ops::tests::assert_close;
    use candle_core::{Device, Var};
    use rand::rngs::SmallRng;

    fn randn(rng: &mut SmallRng, shape: &[usize]) -> Result<Tensor> {
        crate::rng::randn(rng, shape, &Device::Cpu)
    }

    /// An operand of shape `dims`: a variable as stored, or (`transposed`) the transposed view
    /// of a variable stored the other way round, as `w.t()` in a linear layer.
    fn operand(rng: &mut SmallRng, dims: &[usize], transposed: bool) -> Result<(Var, Tensor)> {
        let r = dims.len();
        let mut stored = dims.to_vec();
        if transposed {
            stored.swap(r - 2, r - 1);
        }
        let v = Var::from_tensor(&randn(rng, &stored)?)?;
        let t =
            if transposed { v.as_tensor().transpose(r - 2, r - 1)? } else { v.as_tensor().clone() };
        Ok((v, t))
    }

    /// Values and both gradients against candle's matmul, through a random read-out.
    fn check(a: (&[usize], bool), b: (&[usize], bool)) -> Result<()> {
        let mut rng = <SmallRng as rand::SeedableRng>::seed_from_u64(5);
        let (va, ta) = operand(&mut rng, a.0, a.1)?;
        let (vb, tb) = operand(&mut rng, b.0, b.1)?;
        let ours = matmul(&ta, &tb)?;
        let reference = ta.broadcast_matmul(&tb)?;
        assert_close(&ours, &reference, 1e-5)?;
        let probe = randn(&mut rng, ours.dims())?;
        let g1 = (ours * &probe)?.sum_all()?.backward()?;
        let g2 = (reference * &probe)?.sum_all()?.backward()?;
        for v in [&va, &vb] {
            assert_close(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap(), 1e-4)?;
        }
        Ok(())
    }

    #[test]
    fn matches_candle_in_values_and_gradients_for_every_layout() -> Result<()> {
        // Row-major and transposed views, batched (as attention's heads), a 2-D right operand
        // shared by every leading index (a linear layer), single rows and columns, and products
        // large enough to be split into row blocks across threads.
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            check((&[3, 4], ta), (&[4, 5], tb))?;
            check((&[2, 3, 6, 4], ta), (&[2, 3, 4, 6], tb))?;
            check((&[130, 70], ta), (&[70, 90], tb))?;
        }
        check((&[2, 5, 4], false), (&[4, 3], true))?;
        check((&[1, 4], false), (&[4, 1], false))?;
        check((&[4, 1], false), (&[1, 4], true))?;
        Ok(())
    }

    #[test]
    fn a_layout_sgemm_cannot_read_is_copied_first() -> Result<()> {
        let mut rng = <SmallRng as rand::SeedableRng>::seed_from_u64(2);
        // Every other column: neither dimension has unit stride.
        let a = randn(&mut rng, &[3, 4, 2])?.narrow(2, 0, 1)?.squeeze(2)?;
        assert!(Operand::of(3, 4, a.stride()[0], a.stride()[1]).is_none());
        let b = randn(&mut rng, &[4, 2])?;
        assert_close(&matmul(&a, &b)?, &a.contiguous()?.matmul(&b)?, 1e-6)
    }

    #[test]
    fn mismatched_shapes_are_an_error() -> Result<()> {
        let mut rng = <SmallRng as rand::SeedableRng>::seed_from_u64(3);
        let err = matmul(&randn(&mut rng, &[2, 3, 4])?, &randn(&mut rng, &[3, 5, 2])?).unwrap_err();
        assert!(err.to_string().contains("do not multiply"), "{err}");
        Ok(())
    }
}
