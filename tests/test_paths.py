from concurrent.futures import ThreadPoolExecutor

from tvaudit.paths import cache_dir


def test_cache_dir_checks_concurrently(tmp_path, monkeypatch):
    # rollout workers start together and each checks the cache dir; a shared probe file name made one
    # worker's unlink fail after another's
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path / "cache"))

    def check(_):
        for _ in range(200):
            assert cache_dir() == tmp_path / "cache"

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(check, range(8)))
    assert list((tmp_path / "cache").iterdir()) == []  # no probe left behind
