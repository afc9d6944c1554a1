from mobileposer_export.cli import main

main()
