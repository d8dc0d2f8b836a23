"""narrowpass: two square robots pass a narrow corridor that fits only one of them."""

__version__ = "0.1.0"


def _register() -> None:
    try:
        from narrowpass.envs.gymnasium import register_envs
    except ImportError:  # gymnasium missing: the pure core still works
        return
    register_envs()


_register()
