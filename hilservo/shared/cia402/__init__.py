"""What both sides of a CiA 402 link know: the object dictionary's numbers (``objects``), the EDS the device
serves (``eds``) and the precompiled struct codecs of its PDOs (``codec``)."""
