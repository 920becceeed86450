"""anatomap.planner.caching: the bounded, thread-safe LRU every cache uses."""

import threading
import time

import pytest

from anatomap.planner import caching
from anatomap.planner.caching import BoundedCache


def test_bound_is_respected():
    cache: BoundedCache[int, int] = BoundedCache(3)
    for k in range(10):
        cache.put(k, k * k)
        assert len(cache) <= 3
    assert cache.keys() == [7, 8, 9]
    assert cache.get(0) is None and cache.get(9) == 81


def test_lru_order_hit_refreshes_entry():
    cache: BoundedCache[str, int] = BoundedCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # "a" is now most recent
    cache.put("c", 3)  # evicts "b"
    assert cache.keys() == ["a", "c"]
    assert cache.get_or_create("a", lambda: 99) == 1
    cache.get_or_create("d", lambda: 4)  # evicts "c"
    assert cache.keys() == ["a", "d"]
    assert "c" not in cache and "a" in cache


def test_get_or_create_calls_factory_once_per_miss():
    calls = []
    cache: BoundedCache[str, list[int]] = BoundedCache(4)

    def make():
        calls.append(1)
        return [1]

    first = cache.get_or_create("k", make)
    assert cache.get_or_create("k", make) is first
    assert len(calls) == 1


def test_factory_error_stores_nothing():
    cache: BoundedCache[str, int] = BoundedCache(2)

    def boom() -> int:
        raise RuntimeError("no")

    with pytest.raises(RuntimeError):
        cache.get_or_create("k", boom)
    assert len(cache) == 0


def test_cached_none_and_zero_size():
    cache: BoundedCache[str, None] = BoundedCache(1)
    calls = []
    cache.get_or_create("k", lambda: calls.append(1))
    cache.get_or_create("k", lambda: calls.append(1))
    assert calls == [1]
    off: BoundedCache[str, int] = BoundedCache(0)
    assert off.get_or_create("k", lambda: 5) == 5 and len(off) == 0
    with pytest.raises(ValueError):
        BoundedCache(-1)


def test_pop_and_clear():
    cache: BoundedCache[int, int] = BoundedCache(3)
    cache.put(1, 1)
    cache.put(2, 2)
    assert cache.pop(1) == 1 and cache.pop(1) is None
    cache.clear()
    assert len(cache) == 0


def test_thread_safety_smoke():
    cache: BoundedCache[int, tuple[int, int]] = BoundedCache(5)
    errors = []
    results: dict[int, set[int]] = {k: set() for k in range(20)}
    lock = threading.Lock()

    def work(tid: int) -> None:
        try:
            for i in range(400):
                key = (i * 7 + tid) % 20

                def make(key=key):
                    time.sleep(0)  # let other threads interleave inside the factory
                    return (key, id(object()))

                value = cache.get_or_create(key, make)
                assert value[0] == key
                assert len(cache) <= 5
                with lock:
                    results[key].add(value[1])
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(cache) <= 5 and len(set(cache.keys())) == len(cache)


def test_concurrent_misses_share_one_value():
    cache: BoundedCache[str, object] = BoundedCache(2)
    barrier = threading.Barrier(4)
    got = []

    def make() -> object:
        barrier.wait()  # all four threads are inside the factory at once
        return object()

    threads = [
        threading.Thread(target=lambda: got.append(cache.get_or_create("k", make)))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 4 and all(g is got[0] for g in got)


def test_sizes_are_named_constants():
    assert caching.SCENARIO_CACHE_SIZE >= 1
    assert caching.WORLD_CACHE_SIZE == 3
    assert caching.BALL_OFFSETS_CACHE_SIZE >= 1


def test_module_caches_are_bounded():
    from anatomap.planner.evaluation import sweep
    from anatomap.planner.geometry import cone
    from anatomap.service import worker

    for c in (sweep._SCENARIOS, cone._OFFSETS, worker._SCENARIOS):
        assert isinstance(c, BoundedCache) and c.maxsize >= 1
