"""Training data: the Rust shard loader, its augmentation presets and synthetic shard writers.

```python
from mde.data import ShardLoader, Source
loader = ShardLoader([Source("prep/labeled"), Source("prep/unlabeled", depth_from="pseudo/gen1")],
                     batch_size=4, augment="student", seed=0, rank=rank, world_size=world)
for epoch in range(50):
    loader.set_epoch(epoch)
    for batch in loader:            # {"image": (B,3,H,W) f32, "depth": (B,1,H,W) f32 m, "keys", "index", ...}
        x = torch.from_numpy(batch["image"])   # shares the buffer, no copy
```

See docs/loader.md for the determinism, rank-sharding and fork rules.
"""

from .augment import PRESETS, augment_sample, preset
from .loader import NORMALIZE, ShardLoader, Source, default_threads

__all__ = [
    "NORMALIZE",
    "PRESETS",
    "ShardLoader",
    "Source",
    "augment_sample",
    "default_threads",
    "preset",
]


def __getattr__(name: str):
    # Exceptions live in the native module; import it lazily so `import mde.data` stays cheap.
    if name in ("ShardError", "MdeError"):
        from mde import _native

        return getattr(_native, name)
    raise AttributeError(name)
