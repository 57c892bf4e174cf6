from o3dtrack.cli import main

try:
    main()
finally:
    # CPython marks the process as killed by Ctrl-C when a KeyboardInterrupt leaves a string run
    # by exec() (SciPy imports NumPy's namespace that way), even one caught since, and under
    # ``python -m`` it then ends by SIGINT whatever status main() gave; a string run to its end
    # clears the mark
    exec("pass")
