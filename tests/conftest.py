import jax

# float64 throughout the tests (the library itself never flips global config)
jax.config.update("jax_enable_x64", True)

#: the files that take longest (compiles, fresh processes, notebooks), first, in the
#: order measured (141-211 s each of about 1,030 s): with `--dist loadfile` the workers
#: take whole files in collection order, so a long file collected last (test_tune.py,
#: by name) would leave one worker running it alone
LONGEST_FIRST = (
    "test_reliability.py",
    "test_tune.py",
    "test_simulate.py",
    "test_sweep.py",
    "test_notebooks.py",
    "test_properties.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
