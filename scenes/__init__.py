"""Scene generators: the demo and the test and failure scenes, written as USD stages."""
