from plc_mock.cli import main

main()
