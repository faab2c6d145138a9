def axes(ax):
    """`ax`, or the axes of a new figure (matplotlib imported here, lazily)."""
    if ax is not None:
        return ax
    try:
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("jaxvib.plotting needs matplotlib: pip install 'jaxvib[plot]'.") from e
    _, ax = plt.subplots()
    return ax
