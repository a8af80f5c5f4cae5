from sb3_semdice.finetune.cli import main

main()
