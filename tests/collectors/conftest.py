import pytest


@pytest.fixture(autouse=True, scope="module")
def _private_ray_per_module():
    """Each test module gets its own local Ray (started on demand by the pool) and leaves none behind."""
    yield
    import ray

    if ray.is_initialized():
        ray.shutdown()
