//! The fixed-seed 4:1 split of images that re-training trains on (4/5) and evaluates on
//! (1/5), shared by `train` and `eval` so both always cut the same way.

use super::Rng;

/// A fixed-seed 4:1 split of images by id: the ids are sorted (so the split does not depend
/// on the order they come in), shuffled with `seed`, and the first ⌊n/5⌋ become the
/// evaluation fifth. Returns (training, evaluation) as indices into `ids`, each ascending;
/// disjoint, and together all of `ids`.
pub fn split_80_20<S: AsRef<str>>(ids: &[S], seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..ids.len()).collect();
    order.sort_by(|&a, &b| ids[a].as_ref().cmp(ids[b].as_ref()).then(a.cmp(&b)));
    let mut rng = Rng::derive(seed, 0x0005_E117);
    rng.shuffle(&mut order);
    let n_eval = ids.len() / 5;
    let mut eval: Vec<usize> = order[..n_eval].to_vec();
    let mut train: Vec<usize> = order[n_eval..].to_vec();
    eval.sort_unstable();
    train.sort_unstable();
    (train, eval)
}
