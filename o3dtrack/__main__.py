from o3dtrack.cli import main

main()
