from sb3_semdice.zoo import main

main()
