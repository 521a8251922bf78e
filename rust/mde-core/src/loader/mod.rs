//! The training loader: shuffled, rank-sharded, augmented batches streamed from Arrow IPC shards.
//!
//! * **Index, not data.** Opening a loader reads only each shard's footer, the small metadata
//!   message of every record batch, and the `key`/`height`/`width` columns. Images and depth
//!   are read on demand, one row at a time: from an uncompressed shard by reading exactly the
//!   row's bytes (`pread`), from a compressed one by decompressing that batch's column into a
//!   small byte-bounded cache. Memory therefore stays flat however many shards there are.
//! * **Determinism.** An epoch's order is a pure function of `(seed, epoch)`; every sample's
//!   augmentation of `(seed, epoch, seed_index)` (see [`crate::augment`]). Neither depends on
//!   thread scheduling, prefetch depth or world size.
//! * **Rank sharding.** Every rank computes the same global order `perm` and takes
//!   `perm[rank::world_size]`, truncated to `len(perm) / world_size` samples, so all ranks run
//!   the same number of steps; the `len % world_size` samples at the end of the permutation are
//!   skipped in that epoch (a different few each epoch).
//! * **Threads and fork.** The rayon pool and the caches belong to the loader and are created
//!   lazily for the current process id; after a `fork` the child builds its own on first use
//!   and never touches the parent's (which do not exist in the child). An iterator created
//!   before a fork cannot be used in the child (its producer thread is not there).

//!
//! Data flows through the modules in this order:
//!
//! * `ipc_rows`: random access into one Arrow IPC shard, one cell at a time;
//! * `dataset`: the sources, their manifests and shards, the row index and the key join;
//! * `pairs`: stereo pairs, the `l` and `r` rows of a frame joined by key within a source;
//! * `cache`: the per-process pool, open files and decoded columns;
//! * `read`: one sample's image and depth through those caches;
//! * `sampler`: an epoch's order and each rank's share of it;
//! * `pipeline`: the [`Loader`] and its producer; `decode`: the decoding of a batch;
//! * `cutmix`: CutMix between a finished batch's pseudo-labelled samples;
//! * `buffer_pool`, `epoch_iter`: batch buffers recycled, and the consumer's iterator.

mod buffer_pool;
mod cache;
mod cutmix;
mod dataset;
mod decode;
mod epoch_iter;
mod ipc_rows;
mod pairs;
mod pipeline;
mod read;
mod sampler;
#[cfg(test)]
mod test_support;

pub use buffer_pool::BufferPool;
pub use cutmix::NO_BOX;
pub use dataset::{Dataset, SourceSpec};
pub use epoch_iter::{EpochIter, Next};
#[doc(hidden)]
pub use ipc_rows::RowReader;
pub use pipeline::{Batch, Loader, LoaderOptions};
pub use sampler::Draw;
