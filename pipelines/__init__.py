"""Command-line entry points: thin `main()` functions over calib/, depth/ and recon/."""
