"""The in-memory LRU cache: least recently used out first, bounded by entries and by bytes."""

import pytest

from ctgym.cache import LRUCache


def test_count_bound_evicts_least_recently_used():
    cache = LRUCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # "a" is now the most recent
    cache.put("c", 3)
    assert "b" not in cache and cache.get("a") == 1 and cache.get("c") == 3
    assert cache.get("b", "missing") == "missing"
    assert len(cache) == 2


def test_byte_bound_counts_replacements_and_clears():
    cache = LRUCache(max_bytes=10, sizeof=len)
    cache.put("a", "xxxx")
    cache.put("b", "yyyy")
    cache.put("a", "zz")  # replaced: its old size no longer counts, and it is the most recent
    assert cache.nbytes == 6
    cache.put("c", "wwww")  # 10 bytes: nothing goes
    assert len(cache) == 3
    cache.put("d", "v")  # 11: "b", the least recently used, goes
    assert "b" not in cache and cache.nbytes == 7
    cache.put("e", "u" * 11)  # larger than the bound on its own: everything goes, itself too
    assert len(cache) == 0 and cache.nbytes == 0
    cache.put("f", "t")
    cache.clear()
    assert len(cache) == 0 and cache.nbytes == 0


def test_byte_bound_needs_a_size():
    with pytest.raises(ValueError, match="sizeof"):
        LRUCache(max_bytes=1)
