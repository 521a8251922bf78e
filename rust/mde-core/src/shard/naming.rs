//! File names inside a split or generation directory. Python writes the same names
//! (`mde/kitti/prepare.py`, `mde/pseudo/label.py`); they sort in write order, so a directory
//! listing without a manifest still yields the rows in order.

/// The split's manifest: shard list, row counts, sizes, checksums, provenance.
pub const MANIFEST: &str = "manifest.json";

/// Extension of every shard file.
pub const SHARD_EXTENSION: &str = "arrow";

/// Shard `index` of a prepared split: `part-00000.arrow`.
pub fn part_name(index: usize) -> String {
    format!("part-{index:05}.{SHARD_EXTENSION}")
}

/// Shard `part` written by `rank` of `world` labelling processes:
/// `pseudo-00000-of-00001-00000.arrow`.
pub fn pseudo_name(rank: usize, world: usize, part: usize) -> String {
    format!("pseudo-{rank:05}-of-{world:05}-{part:05}.{SHARD_EXTENSION}")
}

/// Whether `name` is a temporary file of an unfinished write (see [`crate::image::tmp_name`]),
/// never to be read as a shard.
pub fn is_temporary(name: &str) -> bool {
    name.contains(".tmp")
}

/// Whether `name` is a finished shard file.
pub fn is_shard(name: &str) -> bool {
    !is_temporary(name)
        && std::path::Path::new(name)
            .extension()
            .is_some_and(|x| x == SHARD_EXTENSION)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_match_the_python_writers() {
        assert_eq!(part_name(0), "part-00000.arrow");
        assert_eq!(part_name(123456), "part-123456.arrow");
        assert_eq!(pseudo_name(1, 4, 7), "pseudo-00001-of-00004-00007.arrow");
        assert!(is_shard("part-00001.arrow"));
        assert!(!is_shard("part-00001.arrow.tmp-42"));
        assert!(!is_shard("manifest.json"));
        assert!(is_temporary(
            &crate::image::tmp_name(std::path::Path::new("x.arrow")).to_string_lossy()
        ));
    }
}
