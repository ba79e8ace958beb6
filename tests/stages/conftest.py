"""Model tests run single-threaded: on the shared 2-core machines intra-op threads contend with other
work and make small CPU kernels 10-50x slower (measured; see docs/benchmarks.md "Models")."""

import torch

torch.set_num_threads(1)
