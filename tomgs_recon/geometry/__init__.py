"""tomgs_recon.geometry"""
